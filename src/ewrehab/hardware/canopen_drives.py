"""CiA 402 servo drives over CANopen (python-canopen on python-can), one node per joint.

Bring-up (:meth:`CanopenDrives.start`), node by node in the order CiA 301/402 prescribe, each
step checked, a failure raising a one-line :class:`~ewrehab.errors.DeviceError` naming the node,
its joint and the step: NMT reset communication and wait for the boot-up message; identity
(0x1000 device type must be profile 402, 0x1018 vendor/product/revision/serial, kept in
``identity``); mode of operation 0x6060 written and read back from 0x6061; PDO maps written
(RPDO1 controlword + target torque or position, TPDO1 statusword + position actual, TPDO2
velocity actual + torque actual, all synchronous; any other PDO of the dictionary disabled:
nothing assumed of the drive's defaults); heartbeat producer 0x1017; SYNC period 0x1006 (and
0x60C2 where the drive has it); units (0x608F encoder increments per motor revolution, 0x6076
rated torque, with the configured gear ratio; configuration may override); NMT start; the
controlword/statusword state machine to operation enabled, reading the state through the
profile's masks only (drives set the other bits freely). A drive found in fault is not reset:
fault reset is an operator action (:meth:`fault_reset`, ``ewrehab devices --fault-reset``).

Cycle: :meth:`write` sends each node's RPDO (controlword + target) then one SYNC, so the drives
apply the targets together and answer with their TPDOs; :meth:`read` returns the newest state
in SI units (joint side) and checks every node: heartbeat loss, EMCY, a fault (or any state
but operation enabled) in the statusword, NMT state, a TPDO missing for more than
``tpdo_timeout_syncs`` SYNC periods. The first of those latches ``DRIVE_FAULT`` with the node
and the EMCY code in the reason; the supervisor then stops the session. On ``brake(True)`` and
at :meth:`stop` every drive is sent the configured stop (quick stop or disable voltage), then
NMT stop.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from ..errors import DeviceError, UserInputError
from ..joints import JOINTS
from ..timing import TimingHistogram
from ..validated import ValidatedModel
from . import cia402 as C
from .base import DRIVE_FAULT, DRIVE_OK, DriveReading, Drives

log = logging.getLogger(__name__)
DEFAULT_CHANNEL = {"socketcan": "can0", "pcan": "PCAN_USBBUS1", "kvaser": "0", "udp_multicast": "239.74.163.2",
                   "virtual": "ewrehab", "ixxat": "0", "vector": "0", "slcan": "/dev/ttyACM0", "neovi": "1"}
TWO_PI = 2.0 * np.pi


class CanopenConfig(ValidatedModel):
    """The CAN bus, the node of each joint (elbow, wrist, radioulnar; None: no drive) and the
    drives' settings. Units of the overrides: encoder increments per motor revolution, N*m."""

    interface: str = Field(default="socketcan", pattern=r"^[a-z][a-z0-9_]*$")  # any python-can interface
    channel: str | None = None  # None: the interface's usual first channel
    bitrate: int = Field(default=1_000_000, ge=10_000, le=1_000_000)
    node_ids: tuple[int | None, int | None, int | None] = (1, None, None)
    mode: Literal["cst", "csp"] = "cst"
    gear_ratio: tuple[float, float, float] = (50.0, 50.0, 50.0)
    encoder_increments_per_rev: tuple[int | None, int | None, int | None] = (None, None, None)
    rated_torque_nm: tuple[float | None, float | None, float | None] = (None, None, None)
    sync_period_s: float = Field(default=0.001, ge=0.0002, le=0.1)  # the loop period
    heartbeat_ms: int = Field(default=50, ge=10, le=1000)
    heartbeat_timeout_factor: float = Field(default=3.0, ge=1.5, le=20)
    tpdo_timeout_syncs: int = Field(default=10, ge=2, le=1000)
    bootup_timeout_s: float = Field(default=2.0, gt=0, le=30)
    step_timeout_s: float = Field(default=0.5, gt=0, le=10)
    stop_action: Literal["quick_stop", "disable"] = "quick_stop"
    stop_timeout_s: float = Field(default=0.2, gt=0, le=5)
    eds: str | None = None  # a drive's own EDS; default: the shipped standard objects

    @field_validator("node_ids")
    @classmethod
    def _ids(cls, v):
        ids = [n for n in v if n is not None]
        if not ids:
            raise ValueError("at least one joint needs a node id")
        if any(not 1 <= n <= 127 for n in ids) or len(set(ids)) != len(ids):
            raise ValueError("node ids must be distinct, 1..127")
        return v

    @property
    def bus_channel(self) -> str:
        return self.channel or DEFAULT_CHANNEL.get(self.interface, "0")


def parse_node_ids(spec: str) -> tuple[int | None, int | None, int | None]:
    """``1,2,3`` in joint order elbow, wrist, radioulnar; an empty place (``1,,3``) or fewer
    entries (``1``) means no drive on that joint."""
    parts = [p.strip() for p in spec.split(",")]
    if len(parts) > 3 or not all(p.isdigit() or p == "" for p in parts):
        raise UserInputError(f"--node-ids takes up to 3 comma-separated ids (elbow,wrist,radioulnar), got {spec!r}")
    parts += [""] * (3 - len(parts))
    return tuple(int(p) if p else None for p in parts)


def _canopen():
    import canopen  # noqa: PLC0415  (only when a CAN bus is opened)

    return canopen


def open_network(cfg: CanopenConfig):
    """A connected ``canopen.Network`` on the configured bus (DeviceError if it cannot open)."""
    canopen = _canopen()
    net = canopen.Network()
    kw = {"interface": cfg.interface, "channel": cfg.bus_channel}
    if cfg.interface not in ("virtual", "udp_multicast"):
        kw["bitrate"] = cfg.bitrate
    import can  # noqa: PLC0415

    if cfg.interface not in can.VALID_INTERFACES:
        raise DeviceError(f"CAN interface {cfg.interface!r} is not a python-can interface "
                          f"({', '.join(sorted(can.VALID_INTERFACES))})")
    try:
        net.connect(**kw)
    except Exception as e:  # python-can raises interface-specific errors
        raise DeviceError(f"CAN bus {cfg.interface}:{cfg.bus_channel}: cannot open: {' '.join(str(e).split())}") from None
    return net


class _Node:
    """What the master keeps of one drive."""

    def __init__(self, joint: int, node_id: int, remote) -> None:
        self.joint, self.id, self.remote = joint, node_id, remote
        self.name = f"node {node_id} ({JOINTS[joint]})"
        self.booted = threading.Event()
        self.hb_t = 0.0
        self.hb_state = 0
        self.statusword = 0
        self.pos = self.vel = self.torque = 0
        self.tpdo_t = 0.0
        self.tpdo_sync = 0  # SYNCs sent when both TPDOs had last arrived
        self._got = 0
        self.max_lag = 0  # most SYNCs seen sent since the node's last complete TPDO pair
        self.emcy: list[tuple[float, int, int]] = []  # (time, code, error register)
        self.identity: dict[str, int] = {}
        self.per_rad = self.nm_per_permille = 1.0


class CanopenDrives(Drives):
    """The robot's drives on CANopen (see the module docstring). ``now`` is the runtime clock (s)."""

    def __init__(self, cfg: CanopenConfig, now: Callable[[], float] = time.monotonic) -> None:
        self.cfg, self.now = cfg, now
        self.reading = DriveReading()
        self.nodes: list[_Node] = []
        self.network = None
        self.mode = cfg.mode
        self.position_loop = cfg.mode == "csp"
        self.syncs = 0
        self._sync_intervals = TimingHistogram()  # between the SYNCs sent, however long the session (s)
        self._sync_sum_s = 0.0
        self._last_sync = 0.0
        self._stopping = False
        self._hb_timeout = cfg.heartbeat_ms * 1e-3 * cfg.heartbeat_timeout_factor
        self._target_q = np.zeros(3)
        self.fault_time: float | None = None
        self._node_info: dict = {}

    # --- bring-up -----------------------------------------------------------------------------
    def open(self) -> None:
        """Connect to the bus and set up the master's side of every node (no message to them)."""
        if self.network is not None:
            return
        cfg = self.cfg
        canopen = _canopen()
        self.network = open_network(cfg)
        eds = cfg.eds or str(C.EDS)
        for j, nid in enumerate(cfg.node_ids):
            if nid is None:
                continue
            remote = canopen.RemoteNode(nid, canopen.import_od(eds, nid))
            remote.sdo.RESPONSE_TIMEOUT = self.cfg.step_timeout_s
            self.network.add_node(remote)
            n = _Node(j, nid, remote)
            remote.nmt.add_heartbeat_callback(self._on_heartbeat(n))
            remote.emcy.add_callback(self._on_emcy(n))
            self.network.subscribe(0x180 + nid, self._on_tpdo(n, 1))
            self.network.subscribe(0x280 + nid, self._on_tpdo(n, 2))
            self.nodes.append(n)

    def start(self) -> None:
        """Bring every drive up to operation enabled (DeviceError naming node and step)."""
        self.open()
        try:
            for n in self.nodes:
                self._bring_up(n)
            for n in self.nodes:
                self._step(n, "state machine", self._enable, n)
        except BaseException:
            self._disconnect()
            raise
        self.reading.status, self.reading.fault, self.reading.brake = DRIVE_OK, "", False
        t = time.monotonic()
        for n in self.nodes:
            n.tpdo_t, n.tpdo_sync = t, 0
            self._target_q[n.joint] = n.pos / n.per_rad  # CSP holds where the drive is until told otherwise

    def _step(self, n: _Node, step: str, fn, *args):
        try:
            return fn(*args)
        except DeviceError:
            raise
        except Exception as e:  # SDO aborts/timeouts, NMT errors: name the node and the step
            raise DeviceError(f"{n.name}: {step}: {' '.join(str(e).split()) or type(e).__name__}") from None

    def _bring_up(self, n: _Node) -> None:
        cfg, sdo = self.cfg, n.remote.sdo
        # 1. NMT reset communication, then the boot-up message.
        n.booted.clear()
        n.remote.nmt.send_command(0x82)
        if not n.booted.wait(cfg.bootup_timeout_s):
            raise DeviceError(f"{n.name}: NMT reset communication: no boot-up message within {cfg.bootup_timeout_s:g} s "
                              "(check the node id, wiring, termination and bitrate)")
        # 2. Identity.
        dev = self._step(n, "identity (0x1000)", lambda: sdo.upload(C.DEVICE_TYPE, 0))
        dev_type = struct.unpack("<I", dev)[0]
        if dev_type & 0xFFFF != 402:
            raise DeviceError(f"{n.name}: identity: device type 0x{dev_type:08X} is not a CiA 402 drive")
        n.identity = {k: self._step(n, "identity (0x1018)", lambda s=s: sdo[C.IDENTITY][s].raw)
                      for s, k in ((1, "vendor_id"), (2, "product_code"), (3, "revision"), (4, "serial"))}
        n.identity["device_type"] = dev_type
        log.info("%s: identity %s", n.name, {k: f"0x{v:08X}" for k, v in n.identity.items()})
        # 3. Mode of operation, read back.
        mode = C.MODES[cfg.mode]
        self._step(n, "mode of operation (0x6060)", lambda: setattr(sdo[C.MODE], "raw", mode))
        self._wait(n, f"mode of operation: 0x6061 reads back {{}} after writing {mode} to 0x6060",
                   lambda: sdo[C.MODE_DISPLAY].raw, lambda v: v == mode)
        # 4. PDO maps: RPDO1 controlword + target; TPDO1 statusword + position; TPDO2 velocity + torque.
        target = C.TARGET_TORQUE if cfg.mode == "cst" else C.TARGET_POSITION
        self._step(n, "PDO mapping", self._map_pdos, n, target)
        # 5. Heartbeat producer; 6. SYNC period.
        self._step(n, "heartbeat producer (0x1017)", lambda: setattr(sdo[C.HEARTBEAT_TIME], "raw", cfg.heartbeat_ms))
        period_us = int(round(cfg.sync_period_s * 1e6))
        self._step(n, "SYNC period (0x1006)", lambda: setattr(sdo[C.SYNC_PERIOD], "raw", period_us))
        if C.INTERPOLATION_PERIOD in n.remote.object_dictionary:
            self._step(n, "interpolation period (0x60C2)", self._interpolation_period, sdo, period_us)
        # 7. Units.
        inc = cfg.encoder_increments_per_rev[n.joint]
        if inc is None:
            num = self._step(n, "units (0x608F encoder resolution)", lambda: sdo[C.ENCODER_RESOLUTION][1].raw)
            den = self._step(n, "units (0x608F encoder resolution)", lambda: sdo[C.ENCODER_RESOLUTION][2].raw)
            if not num or not den:
                raise DeviceError(f"{n.name}: units: 0x608F encoder resolution reads {num}/{den}; "
                                  "set encoder_increments_per_rev in the configuration")
            inc = num / den
        rated = cfg.rated_torque_nm[n.joint]
        if rated is None:
            rated = self._step(n, "units (0x6076 rated torque)", lambda: sdo[C.RATED_TORQUE].raw) * 1e-3
            if rated <= 0:
                raise DeviceError(f"{n.name}: units: 0x6076 rated torque reads 0; set rated_torque_nm in the configuration")
        gear = cfg.gear_ratio[n.joint]
        n.per_rad = inc * gear / TWO_PI  # increments per joint radian
        n.nm_per_permille = rated * gear / 1000.0  # joint N*m per per-mille of rated motor torque
        # 8. NMT start.
        n.remote.nmt.send_command(0x01)
        self._wait(n, "NMT start: heartbeat reports NMT state {} instead of operational (5)",
                   lambda: n.hb_state, lambda s: s == 5, timeout=max(cfg.step_timeout_s, 3 * cfg.heartbeat_ms * 1e-3))

    def _map_pdos(self, n: _Node, target: int) -> None:
        nid, r = n.id, n.remote
        maps = ((r.rpdo, 1, 0x200 + nid, (C.CONTROLWORD, target)),
                (r.tpdo, 1, 0x180 + nid, (C.STATUSWORD, C.POSITION_ACTUAL)),
                (r.tpdo, 2, 0x280 + nid, (C.VELOCITY_ACTUAL, C.TORQUE_ACTUAL)))
        wanted = {(id(p), k) for p, k, _, _ in maps}
        for pdos in (r.rpdo, r.tpdo):
            for k in pdos.map:
                if (id(pdos), k) not in wanted and pdos.map[k].com_record.od.index in r.object_dictionary:
                    m = pdos.map[k]
                    m.cob_id, m.enabled, m.trans_type = (0x200 if pdos is r.rpdo else 0x180) + 0x100 * (k - 1) + nid, False, None
                    m.clear()
                    m.save()
        for pdos, k, cob, objs in maps:
            m = pdos.map[k]
            m.clear()
            for obj in objs:
                m.add_variable(obj)
            m.cob_id, m.trans_type, m.enabled = cob, 1, True
            m.save()
            count = m.map_array[0].raw
            if count != len(objs):
                raise DeviceError(f"{n.name}: PDO mapping: 0x{m.map_array.od.index:04X} holds {count} entries after writing {len(objs)}")

    @staticmethod
    def _interpolation_period(sdo, period_us: int) -> None:
        value, index = period_us, -6
        while value % 10 == 0 and value >= 10 and index < 0:
            value, index = value // 10, index + 1
        if value > 255:
            raise DeviceError(f"SYNC period {period_us} us does not fit 0x60C2 (value <= 255)")
        sdo[C.INTERPOLATION_PERIOD][1].raw = value
        sdo[C.INTERPOLATION_PERIOD][2].raw = index

    def _wait(self, n: _Node, what: str, get, ok, timeout: float | None = None):
        t_end = time.monotonic() + (timeout or self.cfg.step_timeout_s)
        while True:
            v = self._step(n, what.split(":")[0], get)
            if ok(v):
                return v
            if time.monotonic() > t_end:
                raise DeviceError(f"{n.name}: {what.format(v)}")
            time.sleep(0.005)

    def _enable(self, n: _Node) -> None:
        """Controlword steps to operation enabled, from whatever state the drive is in."""
        sdo = n.remote.sdo
        if self.cfg.mode == "csp":
            sdo[C.TARGET_POSITION].raw = sdo[C.POSITION_ACTUAL].raw  # no jump when enabled
        else:
            sdo[C.TARGET_TORQUE].raw = 0
        t_end = time.monotonic() + 4 * self.cfg.step_timeout_s
        while True:
            sw = sdo[C.STATUSWORD].raw
            s = C.state_of(sw)
            if s == C.ENABLED:
                n.statusword = sw
                n.pos, n.vel = sdo[C.POSITION_ACTUAL].raw, sdo[C.VELOCITY_ACTUAL].raw
                return
            if s in (C.FAULT, C.FAULT_REACTION):
                code = sdo[C.ERROR_CODE].raw if C.ERROR_CODE in n.remote.object_dictionary else 0
                raise DeviceError(f"{n.name}: state machine: drive in fault (statusword 0x{sw:04X}, error code 0x{code:04X}); "
                                  "clear the cause, then reset it deliberately: ewrehab devices --fault-reset")
            if time.monotonic() > t_end:
                raise DeviceError(f"{n.name}: state machine: stuck in '{C.STATE_NAMES[s]}' (statusword 0x{sw:04X})")
            cw = {C.SWITCH_ON_DISABLED: C.CW_SHUTDOWN, C.READY: C.CW_SWITCH_ON, C.SWITCHED_ON: C.CW_ENABLE,
                  C.QUICK_STOP: C.CW_DISABLE_VOLTAGE}.get(s)
            if cw is not None:
                sdo[C.CONTROLWORD].raw = cw
            time.sleep(0.002)

    # --- receive (python-can's notifier thread) ----------------------------------------------
    def _on_heartbeat(self, n: _Node):
        def cb(state: int) -> None:
            n.hb_t, n.hb_state = time.monotonic(), state
            if state == 0:
                n.booted.set()
        return cb

    def _on_emcy(self, n: _Node):
        def cb(err) -> None:
            if err.code != 0:
                n.emcy.append((time.monotonic(), err.code, err.register))
        return cb

    def _on_tpdo(self, n: _Node, which: int):
        """TPDO1 (statusword, position actual) or TPDO2 (velocity actual, torque actual) of ``n``."""
        layout = struct.Struct("<Hi" if which == 1 else "<ih")

        def cb(can_id, data, timestamp) -> None:
            if len(data) >= layout.size:
                if which == 1:
                    n.statusword, n.pos = layout.unpack_from(data)
                else:
                    n.vel, n.torque = layout.unpack_from(data)
                self._tpdo_arrived(n, which)
        return cb

    def _tpdo_arrived(self, n: _Node, which: int) -> None:
        n._got |= which
        if n._got == 3:
            n._got = 0
            n.tpdo_t, n.tpdo_sync = time.monotonic(), self.syncs

    # --- cycle ---------------------------------------------------------------------------------
    def _prime(self) -> None:
        """Before the first tick's state: one SYNC, and wait (up to 50 ms) for every drive's TPDOs,
        so the first reading is of now, not of the bring-up."""
        self.network.send_message(0x80, b"")
        self._last_sync = time.monotonic()
        self.syncs = 1
        self._sync_intervals, self._sync_sum_s = TimingHistogram(), 0.0  # the statistics start here
        t_end = time.monotonic() + 0.05
        while any(n.tpdo_sync < 1 for n in self.nodes) and time.monotonic() < t_end:
            time.sleep(0.0002)

    def read(self) -> DriveReading:
        r = self.reading
        if self.syncs == 0 and self.network is not None:
            self._prime()
        t_oldest = float("inf")
        for n in self.nodes:
            j = n.joint
            r.q[j] = n.pos / n.per_rad
            r.qd[j] = n.vel / n.per_rad
            r.tau[j] = n.torque * n.nm_per_permille
            t_oldest = min(t_oldest, n.tpdo_t)
            if r.status == DRIVE_OK and not self._stopping:
                reason = self._check(n)
                if reason:
                    r.status, r.fault = DRIVE_FAULT, reason
                    self.fault_time = time.monotonic()
        r.t_s = self.now() - (time.monotonic() - t_oldest)  # on the runtime's clock
        return r

    def _check(self, n: _Node) -> str:
        now = time.monotonic()
        if n.emcy:
            _, code, reg = n.emcy[0]
            return f"{n.name}: EMCY 0x{code:04X} (error register 0x{reg:02X}), statusword 0x{n.statusword:04X}"
        s = C.state_of(n.statusword)
        if s in (C.FAULT, C.FAULT_REACTION):
            return f"{n.name}: statusword 0x{n.statusword:04X} reports {C.STATE_NAMES[s]}"
        if s != C.ENABLED:
            return f"{n.name}: left operation enabled: statusword 0x{n.statusword:04X} ({C.STATE_NAMES[s]})"
        if now - n.hb_t > self._hb_timeout:
            return f"{n.name}: heartbeat lost (none for {1e3 * (now - n.hb_t):.0f} ms, timeout {1e3 * self._hb_timeout:.0f} ms)"
        if n.hb_state != 5:
            return f"{n.name}: NMT state {n.hb_state} instead of operational"
        lag = self.syncs - n.tpdo_sync
        if lag > n.max_lag:
            n.max_lag = lag
        if lag > self.cfg.tpdo_timeout_syncs:
            return f"{n.name}: no TPDO for {self.syncs - n.tpdo_sync} SYNC periods (limit {self.cfg.tpdo_timeout_syncs})"
        return ""

    def reference(self, q_rad: np.ndarray) -> None:
        """CSP: the joint positions (3,) rad the drives' own loops follow from the next write
        (held where they are once stopping)."""
        if not self._stopping:
            self._target_q[:] = q_rad

    def write(self, tau_nm: np.ndarray) -> None:
        """CST: joint torques (3,) N*m; CSP: the position target (``set_position_target``) - then SYNC."""
        if self.network is None:
            return
        cw = C.CW_ENABLE if not self._stopping else self._stop_cw()
        for n in self.nodes:
            if self.mode == "cst":
                permille = int(np.clip(round(tau_nm[n.joint] / n.nm_per_permille), -32768, 32767))
                self.network.send_message(0x200 + n.id, struct.pack("<Hh", cw, permille))
            else:
                counts = int(np.clip(round(self._target_q[n.joint] * n.per_rad), -2**31, 2**31 - 1))
                self.network.send_message(0x200 + n.id, struct.pack("<Hi", cw, counts))
        self.network.send_message(0x80, b"")
        now = time.monotonic()
        if self.syncs:
            self._sync_intervals.add(now - self._last_sync)
            self._sync_sum_s += now - self._last_sync
        self._last_sync = now
        self.syncs += 1

    def _stop_cw(self) -> int:
        return C.CW_QUICK_STOP if self.cfg.stop_action == "quick_stop" else C.CW_DISABLE_VOLTAGE

    def brake(self, engaged: bool) -> None:
        """Engaged: every drive gets the configured stop (quick stop: decelerate and hold;
        disable: power stage off, the drive's brake logic holds) from the next write on."""
        if engaged and not self._stopping:
            self._stopping = True
            self.reading.brake = True
            if self.mode == "csp":
                self._target_q[:] = self.reading.q

    def sync_period_stats(self) -> dict[str, float]:
        """Intervals between the SYNCs sent (us), over the whole session: count, median, p99, max,
        and the mean error (percentiles at most 1 % high: :class:`~ewrehab.timing.TimingHistogram`)."""
        h = self._sync_intervals
        if h.n == 0:
            return {"n": 0}
        med, p99 = h.percentiles((50, 99))
        return {"n": int(h.n), "median_us": 1e6 * med, "p99_us": 1e6 * p99, "max_us": 1e6 * h.max_s,
                "mean_error_us": 1e6 * (self._sync_sum_s / h.n - self.cfg.sync_period_s)}

    def stats(self) -> dict:
        """SYNC period statistics, the largest TPDO lag, identities, the stop states and the
        fault reason, for the session record."""
        return {"sync_period": self.sync_period_stats(), "reason": self.reading.fault,
                "fault_detected_monotonic_s": self.fault_time,
                "nodes": {n.id: {"joint": JOINTS[n.joint], "identity": n.identity, "max_tpdo_lag_syncs": n.max_lag}
                          for n in self.nodes} or self._node_info,
                "stop_states": getattr(self, "stop_states", {})}

    def fault_reset(self) -> list[str]:
        """The operator's deliberate fault reset: a controlword bit-7 rising edge (by SDO) on
        every drive whose statusword shows a fault; returns one line per drive reset."""
        self.open()
        done = []
        for n in self.nodes:
            sw = self._step(n, "fault reset", lambda: n.remote.sdo[C.STATUSWORD].raw)
            if C.state_of(sw) in (C.FAULT, C.FAULT_REACTION):
                self._step(n, "fault reset", lambda: setattr(n.remote.sdo[C.CONTROLWORD], "raw", 0))
                self._step(n, "fault reset", lambda: setattr(n.remote.sdo[C.CONTROLWORD], "raw", C.CW_FAULT_RESET))
                n.emcy.clear()
                after = self._step(n, "fault reset", lambda: n.remote.sdo[C.STATUSWORD].raw)
                done.append(f"{n.name}: fault reset, now {C.STATE_NAMES[C.state_of(after)]} (statusword 0x{after:04X})")
        return done

    def stop(self) -> None:
        """The configured stop on every drive (confirmed by statusword or timeout), then NMT stop."""
        if self.network is None:
            return
        self.brake(True)
        t_end = time.monotonic() + self.cfg.stop_timeout_s
        want = (C.QUICK_STOP, C.SWITCH_ON_DISABLED, C.FAULT) if self.cfg.stop_action == "quick_stop" else (C.SWITCH_ON_DISABLED, C.FAULT)
        while time.monotonic() < t_end:
            self.write(np.zeros(3))
            time.sleep(self.cfg.sync_period_s)
            if all(C.state_of(n.statusword) in want and n.tpdo_sync >= self.syncs - 2 for n in self.nodes):
                break
        self.stop_states = {n.id: C.STATE_NAMES[C.state_of(n.statusword)] for n in self.nodes}
        self._node_info = {n.id: {"joint": JOINTS[n.joint], "identity": n.identity, "max_tpdo_lag_syncs": n.max_lag}
                           for n in self.nodes}
        for n in self.nodes:
            n.remote.nmt.send_command(0x02)
        self._disconnect()

    def _disconnect(self) -> None:
        if self.network is not None:
            self.network.disconnect()
            self.network = None
            self.nodes = []


def survey(cfg: CanopenConfig, node_ids: list[int], listen_s: float = 1.0) -> list[dict]:
    """What the bus shows, changing nothing: the nodes heard (heartbeat, boot-up, EMCY, PDO or SDO
    traffic) within ``listen_s`` plus ``node_ids``, each with its NMT state (from its heartbeat),
    identity (0x1018), CiA 402 state (0x6041) and mode (0x6061) read by SDO where it answers."""
    canopen = _canopen()
    logging.getLogger("canopen").setLevel(logging.ERROR)  # a node that does not answer is a row, not a log line
    net = open_network(cfg)
    try:
        heard: dict[int, int | None] = {}

        def on_message(msg) -> None:
            nid, service = msg.arbitration_id & 0x7F, msg.arbitration_id & 0x780
            if nid and service in (0x700, 0x580, 0x180, 0x280, 0x380, 0x480, 0x80):
                heard.setdefault(nid, None)
                if service == 0x700 and msg.data:
                    heard[nid] = msg.data[0] & 0x7F

        net.notifier.add_listener(on_message)
        time.sleep(listen_s)
        rows = []
        for nid in sorted(set(heard) | set(node_ids)):
            remote = canopen.RemoteNode(nid, canopen.import_od(cfg.eds or str(C.EDS), nid))
            remote.sdo.RESPONSE_TIMEOUT = cfg.step_timeout_s
            net.add_node(remote)
            row = {"node": nid, "nmt": _NMT.get(heard.get(nid), "no heartbeat" if nid not in heard or heard[nid] is None
                                              else f"state {heard[nid]}")}
            try:
                row["vendor_id"], row["product_code"], row["revision"], row["serial"] = (
                    remote.sdo[C.IDENTITY][s].raw for s in (1, 2, 3, 4))
                sw = remote.sdo[C.STATUSWORD].raw
                row["statusword"] = sw
                row["cia402"] = C.STATE_NAMES[C.state_of(sw)]
                row["mode"] = remote.sdo[C.MODE_DISPLAY].raw
            except Exception as e:  # a node that does not answer SDO, or is no CiA 402 drive
                row["error"] = " ".join(str(e).split()) or type(e).__name__
            rows.append(row)
        return rows
    finally:
        net.disconnect()


_NMT = {0: "boot-up", 4: "stopped", 5: "operational", 127: "pre-operational"}

