"""The Instrument panel: connect (simulated or a config file), live state, torque and lamp.

The panel only shows and asks: :class:`app.gui.instrument_controller.InstrumentController`
connects, asks for the status (one engine status command, at a low rate while idle, or on
demand: Refresh) and sends the commands through :class:`app.gui.link.InstrumentLink`. During a
run the values come from the run's point documents (:meth:`InstrumentPanel.show_point`).
"""

from __future__ import annotations

from typing import Any

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (
    QButtonGroup,
    QFileDialog,
    QFormLayout,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QPushButton,
    QRadioButton,
    QVBoxLayout,
    QWidget,
)

AXES = (("light", "light arm phi_i"), ("detector", "detector arm phi_r"), ("tilt", "tilt theta"))


class InstrumentPanel(QWidget):
    """Connection choice, live values, device commands."""

    connect_requested = Signal(bool, str)  # simulated, config path
    disconnect_requested = Signal()
    torque_requested = Signal(bool)
    lamp_requested = Signal(bool)
    refresh_requested = Signal()

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        box = QGroupBox("Connection")
        self.sim = QRadioButton("Simulated instrument (emulated devices on real ports)")
        self.real = QRadioButton("Instrument from a config file:")
        self.sim.setChecked(True)
        grp = QButtonGroup(self)
        grp.addButton(self.sim)
        grp.addButton(self.real)
        self.config_path = QLineEdit()
        self.config_path.setPlaceholderText("config TOML (e.g. config/hardware-example.toml)")
        browse = QPushButton("Browse…")
        browse.clicked.connect(self._browse)
        self.connect_btn = QPushButton("Connect")
        self.disconnect_btn = QPushButton("Disconnect")
        self.connect_btn.clicked.connect(self._connect)
        self.disconnect_btn.clicked.connect(self.disconnect_requested)
        self.conn_state = QLabel("not connected")
        g = QGridLayout(box)
        g.addWidget(self.sim, 0, 0, 1, 3)
        g.addWidget(self.real, 1, 0)
        g.addWidget(self.config_path, 1, 1)
        g.addWidget(browse, 1, 2)
        row = QHBoxLayout()
        row.addWidget(self.connect_btn)
        row.addWidget(self.disconnect_btn)
        row.addWidget(self.conn_state, 1)
        g.addLayout(row, 2, 0, 1, 3)

        state = QGroupBox("State")
        form = QFormLayout(state)
        self.axis_labels: dict[str, QLabel] = {}
        for key, text in AXES:
            lab = QLabel("—")
            lab.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
            self.axis_labels[key] = lab
            form.addRow(f"{text}:", lab)
        self.servo_errors = QLabel("—")
        self.torque_label = QLabel("—")
        self.lamp_label = QLabel("—")
        self.detector_label = QLabel("—")
        self.updated = QLabel("—")
        form.addRow("servo errors:", self.servo_errors)
        form.addRow("torque:", self.torque_label)
        form.addRow("lamp:", self.lamp_label)
        form.addRow("detector:", self.detector_label)
        form.addRow("updated:", self.updated)

        ctl = QGroupBox("Controls (idle only; limits and interlock are enforced by the devices)")
        h = QHBoxLayout(ctl)
        self.torque_on = QPushButton("Torque on")
        self.torque_off = QPushButton("Torque off")
        self.lamp_on = QPushButton("Lamp on")
        self.lamp_off = QPushButton("Lamp off")
        self.torque_on.clicked.connect(lambda: self.torque_requested.emit(True))
        self.torque_off.clicked.connect(lambda: self.torque_requested.emit(False))
        self.lamp_on.clicked.connect(lambda: self.lamp_requested.emit(True))
        self.lamp_off.clicked.connect(lambda: self.lamp_requested.emit(False))
        self.refresh = QPushButton("Refresh status")
        self.refresh.setToolTip("read the devices now (one status command run by the engine)")
        self.refresh.clicked.connect(self.refresh_requested)
        for b in (self.torque_on, self.torque_off, self.lamp_on, self.lamp_off, self.refresh):
            h.addWidget(b)

        lay = QVBoxLayout(self)
        lay.addWidget(box)
        lay.addWidget(state)
        lay.addWidget(ctl)
        lay.addStretch(1)
        self.set_connected(False)

    def _browse(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Instrument config", "", "TOML (*.toml)")
        if path:
            self.config_path.setText(path)
            self.real.setChecked(True)

    def _connect(self) -> None:
        self.connect_requested.emit(self.sim.isChecked(), self.config_path.text().strip())

    def set_connected(self, connected: bool, name: str = "", busy: bool = False) -> None:
        self.connect_btn.setEnabled(not connected)
        self.disconnect_btn.setEnabled(connected and not busy)
        for b in (self.torque_on, self.torque_off, self.lamp_on, self.lamp_off, self.refresh):
            b.setEnabled(connected and not busy)
        self.conn_state.setText(f"connected: {name}" if connected else "not connected")
        if not connected:
            for lab in self.axis_labels.values():
                lab.setText("—")

    # ------------------------------------------------------------ values
    def show_poll(self, st: dict[str, Any]) -> None:
        """Show a :meth:`InstrumentLink.poll` result."""
        import time

        pos = st.get("positions", {})
        for key, lab in self.axis_labels.items():
            lab.setText(f"{pos[key]:.2f} deg" if key in pos else "—")
        errs = {k: v for k, v in st.get("servo_errors", {}).items() if v}
        self.show_servo_errors(errs)
        t = st.get("torque")
        self.torque_label.setText("—" if t is None else ("on" if t else "off"))
        lamp = st.get("lamp")
        if lamp is not None:
            self.show_lamp(lamp.on, lamp.ready, lamp.output, lamp.interlock_open, lamp.fault)
        if "reading" in st:
            r = st["reading"]
            self.detector_label.setText(f"{r.value:.4g} A" + (" (OVERFLOW)" if r.overflow else ""))
        elif "reading_error" in st:
            self._error(self.detector_label, st["reading_error"])
        self.updated.setText(time.strftime("%H:%M:%S", time.localtime(st.get("time"))))

    def show_point(self, doc: Any) -> None:
        """A run's point document (:class:`app.documents.PointDoc`): the measured angles, the
        lamp output and the net reading, without a device call."""
        import time

        for key, lab in self.axis_labels.items():
            v = doc.measured.get(key)
            lab.setText(f"{v:.2f} deg" if v is not None else "—")
        self.lamp_label.setStyleSheet("")
        self.lamp_label.setText(f"on (run), output {doc.lamp_output:.3f}")
        self.detector_label.setStyleSheet("")
        self.detector_label.setText(f"{doc.net_a:.4g} A net (point {doc.plan_index})")
        stamp = time.strftime("%H:%M:%S", time.localtime(doc.time))
        self.updated.setText(f"{stamp} (from the run's documents)")

    def show_lamp(self, on: bool, ready: bool, output: float, interlock: bool, fault: bool) -> None:
        text = ("on" if on else "off") + (", ready" if ready else "") + f", output {output:.3f}"
        if interlock:
            text += ", INTERLOCK OPEN"
        if fault:
            text += ", FAULT"
        self.lamp_label.setText(text)
        self.lamp_label.setStyleSheet("color: #c00000" if (interlock or fault) else "")

    def show_servo_errors(self, errs: dict[str, int] | str) -> None:
        if isinstance(errs, str):
            self._error(self.servo_errors, errs)
        elif errs:
            from app.run.commands import describe_hardware_error

            self._error(
                self.servo_errors,
                "; ".join(f"{k}: {describe_hardware_error(v)}" for k, v in errs.items()),
            )
        else:
            self.servo_errors.setStyleSheet("")
            self.servo_errors.setText("none")

    def show_device_error(self, text: str) -> None:
        """A device fault met while polling or in a run, shown where it happened."""
        device = text.split(":", 1)[0].strip().lower()  # DeviceError: "<device>: <message>"
        if device.startswith(("lamp", "light")):
            self._error(self.lamp_label, text)
        elif device.startswith("detector"):
            self._error(self.detector_label, text)
        else:
            self._error(self.servo_errors, text)

    @staticmethod
    def _error(label: QLabel, text: str) -> None:
        label.setStyleSheet("color: #c00000; font-weight: bold")
        label.setText(text)
        label.setWordWrap(True)
