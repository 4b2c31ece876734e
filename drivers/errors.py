"""Device errors: what went wrong, on which device, with the request and the reply."""

from __future__ import annotations


class DeviceError(RuntimeError):
    """A device fault that the caller stopped safely on. ``str()`` is one line for the user."""

    def __init__(self, device: str, message: str, *, request: str = "", reply: str = "") -> None:
        self.device = device
        self.request = request
        self.reply = reply
        super().__init__(f"{device}: {message}")


class LimitError(DeviceError):
    """A move refused before any byte was sent: soft limit or arm separation."""


class DeviceTimeout(DeviceError):
    """The device did not answer (after the bounded retries)."""


class DeviceBusy(DeviceError):
    """The device is held by another process; nothing was sent to it."""
