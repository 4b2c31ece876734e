"""Session files (HDF5, NeXus-style; docs/session-format.md): writer, reader, recovery."""

from app.session.layout import FORMAT_VERSION, POINT_DTYPE, POINT_FIELDS
from app.session.reader import EstimateRecord, Session, SessionTail, read_session
from app.session.recovery import RecoveryReport, recover_session
from app.session.writer import SessionWriter, iso_time, planned_table, write_session

__all__ = [
    "FORMAT_VERSION",
    "POINT_DTYPE",
    "POINT_FIELDS",
    "EstimateRecord",
    "RecoveryReport",
    "Session",
    "SessionTail",
    "SessionWriter",
    "iso_time",
    "planned_table",
    "read_session",
    "recover_session",
    "write_session",
]
