"""microbrdf application layer: command line, config, plans, run engine, sessions, GUI."""

__version__ = "0.1.0"
