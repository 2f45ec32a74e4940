"""Simulated CiA 402 servo drives on CANopen: a ``canopen.LocalNode`` per drive with the shipped
object dictionary (``hardware/cia402_drive.eds``) serving SDO, NMT and heartbeat, plus what a
drive's firmware adds: boot-up after a reset, synchronous RPDOs applied and TPDOs sent at each
SYNC *as mapped in its own object dictionary* (so a master that does not write the maps reads
garbage), the CiA 402 state machine on the controlword, modes CSP (8) and CST (10), EMCY on a
fault, and a joint with inertia, viscous damping and Coulomb friction behind a gear.

Units as a real drive: position in encoder increments (0x608F), velocity in increments/s,
torque in per mille of the rated motor torque (0x6076, mN*m). In CSP the drive closes its own
PD position loop (``bandwidth_hz``) at 2 kHz between SYNCs. Each SYNC advances the drive by
the communication cycle period the master wrote to 0x1006 (as a drive's clock locked to SYNC
does), or by the measured interval when that is 0.

Variants for tests: ``quirky`` starts in mode 0, with other PDO maps (event-driven TPDO of
statusword+torque, RPDO of controlword+target velocity) and statusword bits 8-15 set;
``fault_at_s`` raises an over-current fault (EMCY 0x2310) that long after operation enabled;
``silent_at_s`` stops all its transmissions (heartbeat, TPDO) as a crashed node would;
``boots=False`` never answers at all.

``python -m ewrehab.hardware.peers.cia402_drive --interface udp_multicast --node-ids 1,2``
runs drives in their own process until SIGTERM/Ctrl-C.
"""

from __future__ import annotations

import argparse
import math
import signal
import struct
import threading
import time

import canopen

from .. import cia402 as C

_FMT = {8: "b", 16: "h", 32: "i"}
_UNSIGNED = {C.CONTROLWORD, C.STATUSWORD}


class SimDrive:
    """One drive: node ``node_id`` on ``network`` (a connected ``canopen.Network``)."""

    def __init__(self, network: canopen.Network, node_id: int, *, quirky: bool = False, gear_ratio: float = 50.0,
                 inertia_kgm2: float = 0.02, damping_nms: float = 0.05, friction_nm: float = 0.05,
                 bandwidth_hz: float = 15.0, fault_at_s: float | None = None, silent_at_s: float | None = None,
                 boots: bool = True, boot_delay_s: float = 0.002, position_rad: float = 0.0) -> None:
        self.network, self.id, self.quirky = network, node_id, quirky
        self.gear, self.J, self.b, self.fc = gear_ratio, inertia_kgm2, damping_nms, friction_nm
        self.wn = 2 * math.pi * bandwidth_hz
        self.fault_at_s, self.silent_at_s, self.boot_delay_s = fault_at_s, silent_at_s, boot_delay_s
        self.q, self.qd, self.tau = position_rad, 0.0, 0.0  # joint side: rad, rad/s, N*m (absolute encoder)
        self.state = C.SWITCH_ON_DISABLED
        self.cw = 0
        self.rx: dict[int, int] = {}  # latest RPDO values by object index, applied at SYNC
        self.t_enabled: float | None = None
        self.silent = False
        self.syncs = 0
        self.sync_times: list[float] = []
        self.fault_time: float | None = None
        self._lock = threading.RLock()
        self._layouts: dict[str, list] = {}
        self._rpdo_cobs: list[int] = []
        self.mode = 0
        self._units, self._limit, self._period = (1.0, 1.0), 0.0, 0.0
        self._tpdos = None
        if not boots:
            return
        od = canopen.import_od(str(C.EDS), node_id)
        if quirky:
            self._quirky_defaults(od)
        self.node = canopen.LocalNode(node_id, od)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        network.add_node(self.node)
        network.subscribe(0, self._on_nmt)
        network.subscribe(0x80, self._on_sync)
        self._boot()

    # --- object dictionary --------------------------------------------------------------------
    @staticmethod
    def _quirky_defaults(od) -> None:
        od[C.MODE].default = 0  # the shipped EDS says 10 (CST)
        od[C.TPDO_MAP][0].default, od[C.TPDO_MAP][1].default = 2, (C.STATUSWORD << 16) | 16
        od[C.TPDO_MAP][2].default = (C.TORQUE_ACTUAL << 16) | 16
        od[C.RPDO_MAP][0].default, od[C.RPDO_MAP][1].default = 2, (C.CONTROLWORD << 16) | 16
        od[C.RPDO_MAP][2].default = (C.TARGET_VELOCITY << 16) | 32
        od[C.RPDO_COM][2].default = 1

    def _get(self, index: int, sub: int = 0) -> int:
        obj = self.node.object_dictionary[index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
        return var.decode_raw(self.node.get_data(index, sub))

    def _put(self, index: int, value: int, sub: int = 0) -> None:
        obj = self.node.object_dictionary[index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
        self.node.data_store.setdefault(index, {})[sub] = var.encode_raw(value)

    def statusword(self) -> int:
        sw = C.STATES[self.state][1] | (0x10 if self.state in (C.SWITCHED_ON, C.ENABLED, C.QUICK_STOP) else 0)
        sw |= 0x0200  # remote
        return sw | (0xFF00 if self.quirky else 0)

    def _counts(self) -> tuple[float, float]:
        inc = self._get(C.ENCODER_RESOLUTION, 1) / max(self._get(C.ENCODER_RESOLUTION, 2), 1)
        return inc * self.gear / (2 * math.pi), self._get(C.RATED_TORQUE) * 1e-3 * self.gear / 1000.0  # per rad, N*m per per-mille

    _LIVE = frozenset({C.STATUSWORD, C.POSITION_ACTUAL, C.VELOCITY_ACTUAL, C.TORQUE_ACTUAL, C.MODE_DISPLAY})

    def _on_read(self, index, subindex, od):
        if index not in self._LIVE:
            return None
        with self._lock:
            if index == C.STATUSWORD:
                return self.statusword()
            if index == C.MODE_DISPLAY:
                return self.mode
            per_rad, nm = self._units
            return {C.POSITION_ACTUAL: int(round(self.q * per_rad)), C.VELOCITY_ACTUAL: int(round(self.qd * per_rad)),
                    C.TORQUE_ACTUAL: int(round(self.tau / nm))}[index]

    def _on_write(self, index, subindex, od, data):
        if index == C.MODE and struct.unpack("<b", data)[0] in (C.MODE_CSP, C.MODE_CST):
            self.mode = struct.unpack("<b", data)[0]
        elif index == C.CONTROLWORD:
            with self._lock:
                self._controlword(struct.unpack("<H", data)[0])
        elif 0x1400 <= index < 0x1C00:
            self._layouts.clear()
            self._tpdos = None

    # --- NMT ----------------------------------------------------------------------------------
    def _boot(self, everything: bool = True) -> None:
        """Power-on / reset node (``everything``) or reset communication (the 0x1000-0x1FFF
        objects only): defaults back, boot-up message, pre-operational."""
        self.node.nmt.stop_heartbeat()
        for index in list(self.node.data_store):
            if everything or index < 0x2000:
                del self.node.data_store[index]
        self._layouts.clear()
        if everything:
            self.mode = self._get(C.MODE)
        time.sleep(self.boot_delay_s)
        self.network.send_message(0x700 + self.id, [0])  # boot-up
        self.node.nmt._state = 0
        self.node.nmt.send_command(0x80)  # enter pre-operational; starts the heartbeat of 0x1017

    def _on_nmt(self, can_id, data, timestamp):
        cmd, target = data[0], data[1]
        if target not in (0, self.id) or self.silent:
            return
        if cmd in (0x81, 0x82):
            with self._lock:
                if cmd == 0x81 or self.state != C.FAULT:
                    self.state = C.SWITCH_ON_DISABLED
                self.t_enabled, self.rx = None, {}
                self._boot(everything=cmd == 0x81)
        elif cmd == 0x02:  # stop: the drive's power stage goes off
            with self._lock:
                if self.state != C.FAULT:
                    self.state = C.SWITCH_ON_DISABLED

    # --- CiA 402 ------------------------------------------------------------------------------
    def _controlword(self, cw: int) -> None:
        prev, self.cw = self.cw, cw
        s = self.state
        if s == C.FAULT:
            if cw & 0x80 and not prev & 0x80:
                self.state = C.SWITCH_ON_DISABLED
                self._put(C.ERROR_CODE, 0)
                self._put(C.ERROR_REGISTER, 0)
                self.node.emcy.reset()
            return
        if not cw & 0x02:  # disable voltage
            self.state = C.SWITCH_ON_DISABLED
        elif not cw & 0x04:  # quick stop
            self.state = C.QUICK_STOP if s == C.ENABLED else C.SWITCH_ON_DISABLED if s != C.QUICK_STOP else s
        elif cw & 0x0F == 0x06:
            if s in (C.SWITCH_ON_DISABLED, C.SWITCHED_ON, C.ENABLED):
                self.state = C.READY
        elif cw & 0x0F == 0x07:
            if s in (C.READY, C.ENABLED):
                self.state = C.SWITCHED_ON
        elif cw & 0x0F == 0x0F:
            if s == C.READY:
                self.state = C.SWITCHED_ON
            elif s in (C.SWITCHED_ON, C.QUICK_STOP) and self.mode in (C.MODE_CSP, C.MODE_CST):
                self.state = C.ENABLED
        if self.state == C.ENABLED and s != C.ENABLED:
            self.t_enabled = time.monotonic()

    def _fault(self, code: int = 0x2310) -> None:
        self.state = C.FAULT
        self.fault_time = time.monotonic()
        self._put(C.ERROR_CODE, code)
        self._put(C.ERROR_REGISTER, 0x03)  # generic + current
        self.node.emcy.send(code, 0x03)

    # --- PDOs and SYNC ------------------------------------------------------------------------
    def _layout(self, com: int, mapping: int) -> list:
        """[(cob_id, trans_type, [(index, sub, bits)...])...] of this drive's enabled PDOs."""
        key = f"{com:04X}"
        if key not in self._layouts:
            out = []
            for k in range(2):
                cob = self._get(com + k, 1)
                if cob & C.PDO_INVALID:
                    continue
                entries = []
                for s in range(1, self._get(mapping + k, 0) + 1):
                    v = self._get(mapping + k, s)
                    entries.append((v >> 16, (v >> 8) & 0xFF, v & 0xFF))
                out.append((cob & 0x7FF, self._get(com + k, 2), entries))
            self._layouts[key] = out
        return self._layouts[key]

    def _subscribe_rpdos(self) -> None:
        for cob in self._rpdo_cobs:
            self.network.unsubscribe(cob, self._on_rpdo)
        self._rpdo_cobs = [cob for cob, _, _ in self._layout(C.RPDO_COM, C.RPDO_MAP)]
        for cob in self._rpdo_cobs:
            self.network.subscribe(cob, self._on_rpdo)

    def _on_rpdo(self, can_id, data, timestamp):
        if self.node.nmt._state != 5 or self.silent:
            return
        for cob, _, entries in self._layout(C.RPDO_COM, C.RPDO_MAP):
            if cob != can_id:
                continue
            off = 0
            vals = {}
            for index, _, bits in entries:
                fmt = _FMT[bits].upper() if index in _UNSIGNED else _FMT[bits]
                vals[index] = struct.unpack_from("<" + fmt, data, off)[0]
                off += bits // 8
            with self._lock:
                self.rx.update(vals)

    def _on_sync(self, can_id, data, timestamp):
        now = time.monotonic()
        if self.silent:
            return
        with self._lock:
            if self.silent_at_s is not None and self.t_enabled is not None and now - self.t_enabled >= self.silent_at_s:
                self.silent = True
                self.node.nmt.stop_heartbeat()
                return
            if self.node.nmt._state != 5:
                return
            dt = self._period or (min(now - self.sync_times[-1], 0.05) if self.sync_times else 0.001)
            self.sync_times.append(now)
            self.syncs += 1
            if C.CONTROLWORD in self.rx:
                self._controlword(self.rx.pop(C.CONTROLWORD) & 0xFFFF)
            if self.fault_at_s is not None and self.state == C.ENABLED and now - self.t_enabled >= self.fault_at_s:
                self.fault_at_s = None
                self._fault()
            self._step(dt)
            self._send_tpdos()

    def _step(self, dt: float) -> None:
        per_rad, nm = self._units
        limit = self._limit
        n_sub = max(1, int(math.ceil(dt / 0.0005)))
        h = dt / n_sub
        mode = self.mode
        for _ in range(n_sub):
            if self.state == C.ENABLED and mode == C.MODE_CST:
                tau = self.rx.get(C.TARGET_TORQUE, 0) * nm
            elif self.state == C.ENABLED and mode == C.MODE_CSP:
                q_t = self.rx.get(C.TARGET_POSITION, int(round(self.q * per_rad))) / per_rad
                tau = self.J * (self.wn ** 2 * (q_t - self.q) - 2 * self.wn * self.qd)
            elif self.state == C.QUICK_STOP:
                tau = -self.J * 4 * self.wn * self.qd  # brake to standstill, then hold
            else:
                tau = 0.0  # power stage off
            tau = min(max(tau, -limit), limit)
            fr = -self.fc * math.tanh(self.qd / 0.01)
            self.qd += h * (tau - self.b * self.qd + fr) / self.J
            self.q += h * self.qd
            self.tau = tau

    def _send_tpdos(self) -> None:
        if self._tpdos is None:
            self._tpdos = [(cob, trans, struct.Struct("<" + "".join(
                (_FMT[bits].upper() if index in _UNSIGNED else _FMT[bits]) for index, _, bits in entries)),
                [index for index, _, _ in entries]) for cob, trans, entries in self._layout(C.TPDO_COM, C.TPDO_MAP)]
        for cob, trans, packer, indices in self._tpdos:
            if 1 <= trans <= 240 and self.syncs % trans == 0:
                self.network.send_message(cob, packer.pack(*[self._value(i) for i in indices]))

    def _value(self, index: int) -> int:
        live = self._on_read(index, 0, None)
        return live if live is not None else self._get(index)

    def on_started(self) -> None:
        """Called on NMT start: take the units and PDO maps as now configured."""
        with self._lock:
            self._layouts.clear()
            self._tpdos = None
            self._units = self._counts()
            self._limit = self._get(C.MAX_TORQUE) * self._units[1]
            self._period = self._get(C.SYNC_PERIOD) * 1e-6  # the cycle the master configured (0: measure)
            self._subscribe_rpdos()


def _watch_start(drive: SimDrive):
    def on_nmt(can_id, data, timestamp):
        if data[0] == 0x01 and data[1] in (0, drive.id) and not drive.silent:
            drive.on_started()
    return on_nmt


def run_drives(network: canopen.Network, node_ids, **kw) -> list[SimDrive]:
    """Simulated drives ``node_ids`` on a connected network; per-node keyword overrides may be
    given as ``{node_id: {...}}`` under ``per_node``."""
    per_node = kw.pop("per_node", {})
    drives = []
    for nid in node_ids:
        d = SimDrive(network, nid, **{**kw, **per_node.get(nid, {})})
        if hasattr(d, "node"):
            network.subscribe(0, _watch_start(d))
        drives.append(d)
    return drives


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Simulated CiA 402 drives on a python-can bus.")
    ap.add_argument("--interface", default="udp_multicast")
    ap.add_argument("--channel", default="239.74.163.2")
    ap.add_argument("--bitrate", type=int, default=1_000_000)
    ap.add_argument("--node-ids", default="1")
    ap.add_argument("--quirky", action="store_true", help="mode 0 at start, other PDO maps, statusword bits 8-15 set")
    ap.add_argument("--fault", action="append", default=[], metavar="NODE:S",
                    help="node NODE faults (EMCY 0x2310) S seconds after operation enabled")
    ap.add_argument("--silent", action="append", default=[], metavar="NODE:S", help="node NODE falls silent after S s")
    ap.add_argument("--position-deg", action="append", default=[], metavar="NODE:DEG", help="joint position at power-on")
    a = ap.parse_args(argv)
    per_node: dict[int, dict] = {}
    for spec, key, scale in ([(s, "fault_at_s", 1.0) for s in a.fault] + [(s, "silent_at_s", 1.0) for s in a.silent]
                             + [(s, "position_rad", math.pi / 180) for s in a.position_deg]):
        nid, _, v = spec.partition(":")
        per_node.setdefault(int(nid), {})[key] = float(v) * scale
    net = canopen.Network()
    net.connect(interface=a.interface, channel=a.channel, bitrate=a.bitrate)
    drives = run_drives(net, [int(n) for n in a.node_ids.split(",")], quirky=a.quirky, per_node=per_node)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"simulated CiA 402 drives {a.node_ids} on {a.interface}:{a.channel}", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    for d in drives:
        if d.fault_time is not None:
            print(f"node {d.id} fault at {d.fault_time:.6f}", flush=True)
    net.disconnect()


if __name__ == "__main__":
    main()
