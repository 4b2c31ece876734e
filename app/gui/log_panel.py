"""The Log panel: Python logging records (and the run's log documents) shown in a widget.

:class:`QtLogHandler` is a :class:`logging.Handler` that may be called from any thread; it emits a
Qt signal, so the text is appended in the GUI thread.
"""

from __future__ import annotations

import logging

from PySide6.QtCore import QObject, Signal
from PySide6.QtGui import QFontDatabase
from PySide6.QtWidgets import QPlainTextEdit, QVBoxLayout, QWidget


class _Emitter(QObject):
    line = Signal(str, str)  # level name, text


class QtLogHandler(logging.Handler):
    """Forwards log records to :attr:`emitter.line` (level, formatted text)."""

    def __init__(self, level: int = logging.INFO) -> None:
        super().__init__(level)
        self.emitter = _Emitter()
        self.setFormatter(
            logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s", "%H:%M:%S")
        )

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.emitter.line.emit(record.levelname, self.format(record))
        except RuntimeError:  # the emitter was deleted at exit
            pass


class LogPanel(QWidget):
    """A read-only, bounded log view (the newest ``max_lines`` lines)."""

    COLOURS = {"WARNING": "#a06000", "ERROR": "#c00000", "CRITICAL": "#c00000"}

    def __init__(self, max_lines: int = 5000, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.text = QPlainTextEdit(readOnly=True)
        self.text.setMaximumBlockCount(max_lines)
        self.text.setFont(QFontDatabase.systemFont(QFontDatabase.SystemFont.FixedFont))
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.text)
        self.handler = QtLogHandler()
        self.handler.emitter.line.connect(self.append)

    def append(self, level: str, text: str) -> None:
        colour = self.COLOURS.get(level.upper())
        if colour:
            self.text.appendHtml(f'<span style="color:{colour}">{_escape(text)}</span>')
        else:
            self.text.appendPlainText(text)

    def lines(self) -> list[str]:
        return self.text.toPlainText().splitlines()


def _escape(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
