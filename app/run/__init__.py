"""The run room: what prepares and runs a measurement, shared by ``acquire`` and the GUI.

- :mod:`app.run.vgrid` — the one V grid type (per plane theta, repeated points averaged);
- :mod:`app.run.estimate_job` — the one estimator call (live, offline, replay);
- :mod:`app.run.live_estimate` — the live estimator, a document-stream consumer;
- :mod:`app.run.service` — prepares a run (instrument, plan, session, calibration policy) and
  runs it.
"""
