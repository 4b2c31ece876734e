"""The SCPI detector driver against the emulated picoammeter: real pyserial over a pty."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from drivers.base import Detector
from drivers.detector import DetectorConfig, ReplyFormatError, ScpiDetector
from drivers.errors import DeviceError, DeviceTimeout
from drivers.sim.clock import SimClock
from drivers.sim.scpi_detector import Q_E, DetectorEmulatorConfig, ScpiDetectorEmulator
from estimation.errors import InputError

FAST = {"timeout_s": 0.1, "flush_wait_s": 0.02, "retries": 3}


class Signal:
    """A settable photocurrent (A) standing in for the virtual world."""

    def __init__(self, amps: float) -> None:
        self.amps = amps

    def __call__(self) -> float:
        return self.amps


@pytest.fixture
def clock() -> SimClock:
    return SimClock("fast")


def _meter(clock, amps=1.5e-9, **emu):
    signal = Signal(amps)
    cfg = DetectorEmulatorConfig(**emu) if emu else DetectorEmulatorConfig().quiet()
    return ScpiDetectorEmulator(clock, signal, cfg), signal


@pytest.fixture
def quiet(clock):
    emu, signal = _meter(clock)
    with emu:
        yield emu, signal


def _connect(emu, **over) -> ScpiDetector:
    det = ScpiDetector(DetectorConfig.from_dict({"port": emu.slave_path, **FAST, **over}))
    det.connect()
    return det


@pytest.fixture
def det(quiet):
    d = _connect(quiet[0])
    yield d
    d.close()


def _reads(emu) -> int:
    return sum(line.strip().upper() == "READ?" for line in emu.requests)


# ------------------------------------------------------------------------------------ config
def test_config_validation_names_the_key():
    with pytest.raises(InputError, match=r"\[detector\]: port must be set"):
        DetectorConfig.from_dict({})
    with pytest.raises(InputError, match=r"\[detector\]: unknown key 'baud'"):
        DetectorConfig.from_dict({"port": "/dev/x", "baud": 9600})
    with pytest.raises(InputError, match="unknown command 'fetch'"):
        DetectorConfig.from_dict({"port": "/dev/x", "commands": {"fetch": "FETC?"}})
    with pytest.raises(InputError, match="commands.set_nplc has a bad placeholder"):
        DetectorConfig.from_dict({"port": "/dev/x", "commands": {"set_nplc": "NPLC {n}"}})
    with pytest.raises(InputError, match="read_regex needs the named group"):
        DetectorConfig.from_dict({"port": "/dev/x", "read_regex": r"(\S+)"})
    with pytest.raises(InputError, match="timeout_s must be a number"):
        DetectorConfig.from_dict({"port": "/dev/x", "timeout_s": "1"})
    cfg = DetectorConfig.from_dict(
        {"port": "/dev/x", "commands": {"read": "MEAS?"}, "fixed_range_a": 2e-6}
    )
    assert cfg.commands["read"] == "MEAS?" and cfg.commands["idn"] == "*IDN?"
    assert cfg.fixed_range_a == 2e-6
    cfg = DetectorConfig.from_dict({"port": "/dev/x", "overflow_status_bit": -1})
    assert cfg.overflow_status_bit is None


# ------------------------------------------------------------------------------------ basics
def test_identify_is_one_line(det, quiet):
    emu, _ = quiet
    assert isinstance(det, Detector)
    assert det.idn == emu.config.idn
    assert det.identify().startswith("KEITHLEY INSTRUMENTS INC.,MODEL 6485,")
    assert emu.requests == ["*IDN?", "*IDN?"]


def test_configure_sets_the_meter_and_the_error_queue_is_clean(det, quiet, clock):
    emu, signal = quiet
    assert abs(det.read().value) < 1e-12  # after *RST zero check shorts the input
    det.configure(nplc=2.0, auto_range=True)
    assert emu.nplc == 2.0 and emu.auto_range and not emu.zero_check
    sent = emu.requests[emu.requests.index("*RST") :]
    assert sent == [
        "*RST",
        "*CLS",
        "CONF:CURR",
        "SYST:ZCH OFF",
        "SENS:CURR:NPLC 2",
        "SENS:CURR:RANG:AUTO ON",
        "SYST:ERR?",
    ]
    t0 = clock.now()
    r = det.read()
    assert clock.now() - t0 == pytest.approx(2.0 / 50.0)  # integration time in virtual time
    assert r.value == pytest.approx(signal.amps + emu.config.dark_a, rel=1e-6)
    assert emu.range_a == 2e-9


def test_configuration_errors_are_reported(quiet):
    emu, _ = quiet
    d = _connect(emu, commands={"configure": ["CONF:CURR", "CONF:VOLT"]})
    try:
        with pytest.raises(DeviceError, match=r"detector: meter reported -113 'Undefined header'"):
            d.configure(nplc=1.0)
        with pytest.raises(DeviceError, match=r"-222 'Data out of range'"):
            d.configure(nplc=100.0)
    finally:
        d.close()


def test_fixed_range(quiet):
    emu, signal = quiet
    d = _connect(emu, fixed_range_a=2e-6)
    try:
        d.configure(auto_range=False)
        assert not emu.auto_range and emu.range_a == 2e-6
        assert d.read().value == pytest.approx(signal.amps + emu.config.dark_a, rel=1e-6)
    finally:
        d.close()


# ------------------------------------------------------------------------------------ parsing
@pytest.mark.parametrize(
    "reply",
    [
        "+1.234567E-09,+1.234560E+01,+0.000000E+00",  # no unit
        "+1.234567E-09A,+1.234560E+01",  # no status
        "1.234567E-09A,+1.234560E+01,+0.000000E+00",  # no sign
        "+1.23457E-09A,+1.234560E+01,+0.000000E+00",  # wrong digit count
        " +1.234567E-09A,+1.234560E+01,+0.000000E+00",  # leading blank
        "+1.234567E-09A,+1.234560E+01,+0.000000E+00,",  # trailing comma
        "+1.234567E-09A,+1.234560E+01,+5.000000E-01",  # status not an integer
        "",
    ],
)
def test_read_reply_parsing_is_strict(reply):
    d = ScpiDetector(DetectorConfig.from_dict({"port": "/dev/null"}))
    with pytest.raises(ReplyFormatError):
        d.parse_reading(reply)


def test_read_reply_parsing_accepts_the_format():
    d = ScpiDetector(DetectorConfig.from_dict({"port": "/dev/null"}))
    assert d.parse_reading("-1.234567E-09A,+1.234560E+01,+0.000000E+00") == (-1.234567e-9, False)
    assert d.parse_reading("+9.900000E+37A,+1.234560E+01,+1.000000E+00") == (9.9e37, True)
    assert d.parse_reading("+1.000000E-09A,+1.234560E+01,+1.000000E+00")[1]  # status bit


def test_garbage_is_retried(det, quiet):
    emu, signal = quiet
    det.configure()
    emu.inject_garbage(2)
    n0 = _reads(emu)
    r = det.read()
    assert r.value == pytest.approx(signal.amps + emu.config.dark_a, rel=1e-6)
    assert _reads(emu) - n0 == 3


def test_persistent_garbage_is_an_error_quoting_the_reply(det, quiet):
    emu, _ = quiet
    det.configure()
    emu.inject_garbage(100)
    with pytest.raises(
        DeviceError, match=r"unreadable reply to 'READ\?' after 4 attempts: '#"
    ) as e:
        det.read()
    assert e.value.request == "READ?" and e.value.reply.startswith("#")
    emu.clear_faults()  # back to normal: the meter answers again
    assert not det.read().overflow


# ------------------------------------------------------------------------------------ timeouts
def test_missing_reply_is_retried(det, quiet):
    emu, signal = quiet
    det.configure()
    emu.drop_replies(1)
    n0 = _reads(emu)
    r = det.read()
    assert r.value == pytest.approx(signal.amps + emu.config.dark_a, rel=1e-6)
    assert _reads(emu) - n0 == 2


def test_late_reply_is_not_taken_for_a_fresh_one(det, quiet):
    emu, signal = quiet
    det.configure()
    emu.delay_replies(1, 0.15)  # longer than the 0.1 s timeout
    assert det.read().value == pytest.approx(signal.amps + emu.config.dark_a, rel=1e-6)
    signal.amps = 7.0e-9  # a new point: the next reading must be of it
    assert det.read().value == pytest.approx(7.0e-9 + emu.config.dark_a, rel=1e-6)


def test_no_reply_at_all_is_a_timeout(det, quiet):
    emu, _ = quiet
    det.configure()
    emu.drop_replies(100)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"no reply to 'READ\?' within .* \(4 attempts\)"):
        det.read()
    assert time.monotonic() - t0 < 2.0


# ------------------------------------------------------------------------------------ overflow
def test_overflow_on_a_fixed_range_is_flagged(quiet):
    emu, signal = quiet
    d = _connect(emu, fixed_range_a=2e-9)
    try:
        d.configure(auto_range=False)
        signal.amps = 5e-9
        r = d.read(3)
        assert r.overflow and math.isnan(r.value) and math.isnan(r.std)
        signal.amps = 1e-9
        assert not d.read().overflow
    finally:
        d.close()


def test_overflow_with_lagging_auto_range_is_retried(clock):
    emu, signal = _meter(
        clock,
        amps=1e-9,
        autorange_lag=True,
        read_noise_a=0.0,
        range_noise_fraction=0.0,
        shot_noise=False,
    )
    with emu:
        d = _connect(emu)
        try:
            d.configure()
            d.read()
            d.read()
            assert emu.range_a == 2e-9
            signal.amps = 1e-6  # a step up: the meter overflows once, then up-ranges
            n0 = _reads(emu)
            r = d.read()
            assert not r.overflow
            assert r.value == pytest.approx(1e-6 + emu.config.dark_a, rel=1e-6)
            assert _reads(emu) - n0 == 2 and emu.range_a == 2e-6
            signal.amps = 1.0  # beyond the top range: overflow even with auto range
            assert d.read().overflow
        finally:
            d.close()


# ------------------------------------------------------------------------------------ averaging
def test_averaging_n_reads(clock):
    emu, signal = _meter(
        clock, amps=1e-9, read_noise_a=1e-12, range_noise_fraction=0.0, shot_noise=False, seed=3
    )
    with emu:
        d = _connect(emu)
        try:
            d.configure(nplc=1.0)
            n0, t0 = _reads(emu), clock.now()
            r = d.read(16)
            assert r.n == 16 and _reads(emu) - n0 == 16
            assert clock.now() - t0 == pytest.approx(16 / 50.0)
            assert r.value == pytest.approx(1e-9 + emu.config.dark_a, abs=4 * 1e-12 / 4)
            assert 0.4e-12 < r.std < 1.6e-12
        finally:
            d.close()


def test_read_noise_statistics(clock):
    emu, _ = _meter(
        clock, amps=1e-9, read_noise_a=1e-12, range_noise_fraction=0.0, shot_noise=False, seed=11
    )
    with emu:
        d = _connect(emu)
        try:
            d.configure(nplc=1.0)
            r = d.read(400)
            assert r.std == pytest.approx(1e-12, rel=0.1)
            assert r.value == pytest.approx(1e-9 + emu.config.dark_a, abs=3 * 1e-12 / 20)
        finally:
            d.close()


def test_shot_noise_statistics(clock):
    emu, _ = _meter(
        clock, amps=1e-6, read_noise_a=0.0, range_noise_fraction=0.0, shot_noise=True, seed=12
    )
    with emu:
        d = _connect(emu)
        try:
            d.configure(nplc=0.01)  # T = 0.2 ms, B = 2.5 kHz
            values = np.array([d.read().value for _ in range(400)])
            expected = math.sqrt(2 * Q_E * (1e-6 + emu.config.dark_a) * 2500.0)
            assert emu.noise_std(1e-6) == pytest.approx(expected, rel=1e-3)
            assert values.std(ddof=1) == pytest.approx(expected, rel=0.1)
        finally:
            d.close()


def test_fast_clock_costs_no_wall_time(det, quiet, clock):
    det.configure(nplc=50.0)  # 1 s a reading
    t_wall, t_sim = time.monotonic(), clock.now()
    det.read(10)
    assert clock.now() - t_sim == pytest.approx(10.0)
    assert time.monotonic() - t_wall < 1.0


def test_real_clock_integration_takes_wall_time():
    clock = SimClock("real")
    emu, signal = _meter(clock, amps=2e-9)
    with emu:
        d = _connect(emu)
        try:
            d.configure(nplc=1.0)  # 20 ms a reading at 50 Hz
            t0 = time.monotonic()
            r = d.read(5)
            assert time.monotonic() - t0 >= 5 * 0.02
            assert r.value == pytest.approx(2e-9 + emu.config.dark_a, rel=1e-6)
        finally:
            d.close()
