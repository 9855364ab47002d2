"""Independent CiA 402 drives (python `canopen` LocalNodes with can-bridge/drive.eds) under
can-bridge's master role.

usage: drives.py --iface vcan0 --eds can-bridge/drive.eds --nodes 1,2 --cycles N
                 [--fault-node 2 --fault-at 100] [--stall-on-start 0.1]
                 [--stall-first-sync 0.3] [--idle-end 1.5] [--timeout 120]

Each node is a `canopen.LocalNode` built from the EDS: its SDO server answers from the
dictionary, its PDO maps are the EDS's. What a LocalNode does not do is written here from
CiA 301 / CiA 402, independently of can-bridge's drive: NMT with the boot-up message after
a reset (canopen's NmtSlave only changes its state), TPDOs at each SYNC in operational
(TPDO3, transmission type 0, when its content changed), RPDOs applied only in operational,
and the CiA 402 power state machine with the plain statusword values of CiA 402 (bit 4
"voltage enabled" clear, unlike can-bridge's drive: the master must decode with the masks).
The motor is a servo that follows its target position 0x607A with a first-order lag.

Checked (PY-CHECK lines, see common.py): the master's boot of every node in order (NMT
reset communication, boot-up, SDO writes 0x1017, 0x1016:1, 0x6060, NMT start, controlwords
shutdown, switch on, enable operation), its heartbeat period, one RPDO2 (and RPDO4 first)
per SYNC in operation enabled and none otherwise, the reference in 0x607A, and its fault
recovery when --fault-node sends an EMCY and faults at its --fault-at-th enabled cycle
(rising bit 7, then shutdown, switch on, enable operation). Slow drives, as python on a
freshly booted emulated machine is now and then: with --stall-on-start S the first NMT start
takes S seconds (the heartbeat says pre-operational meanwhile, and the SYNCs that come queue
behind the start: the drive answers every one of them once it is operational); with
--stall-first-sync S each node takes S seconds to answer its first SYNC in operational. A
master that takes an answer to an earlier SYNC for the current one's is behind from then
on, which the per-cycle checks below catch. The script ends once SYNCs
stopped for --idle-end s after at least --cycles of them (the master exits after its run).
"""

import argparse
import struct
import threading
import time

import canopen

from common import Checks, Counter, Recorder, finish, mapped, received_counts

MASTER_ID = 0x7F

# CiA 402 statusword (bits 0..6) per state, with bit 9 (remote).
NOT_READY, SOD, RTSO, SO, OE, QSA, FRA, FAULT = (
    "not ready to switch on", "switch on disabled", "ready to switch on", "switched on",
    "operation enabled", "quick stop active", "fault reaction active", "fault")
STATUSWORD = {NOT_READY: 0x00, SOD: 0x40, RTSO: 0x21, SO: 0x23, OE: 0x27, QSA: 0x07,
              FRA: 0x0F, FAULT: 0x08}
REMOTE = 0x0200


def command_of(controlword):
    """The CiA 402 device control command a controlword encodes (bits 7, 3..0)."""
    if controlword & 0x82 == 0x00:
        return "disable voltage"
    if controlword & 0x86 == 0x02:
        return "quick stop"
    if controlword & 0x87 == 0x06:
        return "shutdown"
    if controlword & 0x8F == 0x07:
        return "switch on"
    if controlword & 0x8F == 0x0F:
        return "enable operation"
    return None


# (state, command) -> next state, CiA 402-2 figure "power drive system state machine".
TRANSITIONS = {
    (SOD, "shutdown"): RTSO,              # 2
    (RTSO, "switch on"): SO,              # 3
    (RTSO, "enable operation"): OE,       # 3 + 4
    (SO, "enable operation"): OE,         # 4
    (OE, "switch on"): SO,                # 5
    (SO, "shutdown"): RTSO,               # 6
    (RTSO, "disable voltage"): SOD,       # 7
    (RTSO, "quick stop"): SOD,            # 7
    (OE, "shutdown"): RTSO,               # 8
    (OE, "disable voltage"): SOD,         # 9
    (SO, "disable voltage"): SOD,         # 10
    (SO, "quick stop"): SOD,              # 10
    (OE, "quick stop"): QSA,              # 11
    (QSA, "disable voltage"): SOD,        # 12
}


class Drive:
    """One simulated drive on a canopen LocalNode."""

    def __init__(self, sim, node_id):
        self.sim = sim
        self.node = canopen.LocalNode(node_id, sim.args.eds)
        self.id = node_id
        self.nmt = 0x00
        self.state = NOT_READY
        self.controlword = 0
        self.error_code = 0
        self.error_register = 0
        self.target = 0
        self.position = 0.0
        self.velocity = 0
        self.uq_mv = 0
        self.ud_mv = 0
        self.last_tpdo3 = None
        self.events = []            # the boot and recovery as seen by this node
        self.n_syncs = 0
        self.n_enabled_cycles = 0
        self.n_rpdo2 = 0
        self.n_rpdo4 = 0
        self.rpdo2_this_cycle = 0
        self.max_rpdo2_per_cycle = 0
        self.trace = []
        self.rpdo4_before_rpdo2 = True
        self.rpdo2_not_enabled = []  # cycles in which an RPDO2 came while not enabled
        self.n_rpdo2_with_target = 0  # RPDO2 after the first RPDO4 (the controller answers)
        self.targets = set()
        self.dropped = 0             # RPDOs outside operational
        self.faulted_at = None
        self.recovered_at = None

    # -- the dictionary ------------------------------------------------------------------

    def setup(self, network):
        network.add_node(self.node)
        # Our NMT slave instead of canopen's (which sends no boot-up after a reset).
        network.unsubscribe(0, self.node.nmt.on_command)
        network.subscribe(0, self.on_nmt)
        network.subscribe(0x80, self.on_sync)
        self.node.add_read_callback(self.on_read)
        self.node.add_write_callback(self.on_write)
        for pdo in (self.node.tpdo, self.node.rpdo):
            pdo.read(from_od=True)
        self.node.rpdo[1].add_callback(lambda m: self.on_rpdo(1, m))
        self.node.rpdo[2].add_callback(lambda m: self.on_rpdo(2, m))
        self.node.rpdo[3].add_callback(lambda m: self.on_rpdo(3, m))
        self.node.rpdo[4].add_callback(lambda m: self.on_rpdo(4, m))
        self.boot()

    def on_read(self, index, subindex, od):
        live = {
            (0x6041, 0): self.statusword(),
            (0x6064, 0): int(self.position),
            (0x606C, 0): self.velocity,
            (0x603F, 0): self.error_code,
            (0x1001, 0): self.error_register,
            (0x6040, 0): self.controlword,
        }
        return live.get((index, subindex))

    def on_write(self, index, subindex, od, data):
        value = od.decode_raw(data)
        self.events.append(f"sdo {index:04X}:{subindex}={value:#x}")
        if index == 0x6040:
            self.on_controlword(value)

    def statusword(self):
        return STATUSWORD[self.state] | REMOTE

    # -- NMT ------------------------------------------------------------------------------

    def boot(self):
        """Power-up or reset: boot-up message, then pre-operational with the heartbeat."""
        self.node.nmt.stop_heartbeat()
        self.sim.network.send_message(0x700 + self.id, [0x00])
        self.events.append("boot-up")
        self.nmt = 0x7F
        self.node.nmt._state = 0x7F
        self.last_tpdo3 = None
        if self.state == NOT_READY:
            self.state = SOD  # transition 1
        period_ms = self.node.sdo[0x1017].raw
        if period_ms:
            self.node.nmt.start_heartbeat(period_ms)

    def on_nmt(self, can_id, data, timestamp):
        if len(data) != 2 or data[1] not in (0, self.id):
            return
        with self.sim.lock:
            command = data[0]
            self.events.append(f"nmt {command:#04x}")
            if command in (0x81, 0x82):
                # Reset node restores every object, reset communication 0x1000..0x1FFF.
                for index in list(self.node.data_store):
                    if command == 0x81 or 0x1000 <= index <= 0x1FFF:
                        del self.node.data_store[index]
                if command == 0x81:
                    self.state = NOT_READY
                    self.error_code = self.error_register = 0
                self.boot()
                return
            new = {0x01: 0x05, 0x02: 0x04, 0x80: 0x7F}.get(command)
            if new is None:
                return
            stall = self.sim.args.stall_on_start
            if new == 0x05 and stall > 0 and not self.sim.stalled_on_start:
                # The notifier thread stalls: every frame meanwhile waits in the socket.
                self.sim.stalled_on_start = True
                time.sleep(stall)
            if self.nmt == 0x05 and new != 0x05 and self.state == OE:
                self.state = SOD  # leaving operational: quick stop, then switch on disabled
            if new == 0x05 and self.nmt != 0x05:
                self.last_tpdo3 = None
            self.nmt = new
            self.node.nmt._state = new
            self.node.nmt.update_heartbeat()

    # -- PDOs -----------------------------------------------------------------------------

    def on_sync(self, can_id, data, timestamp):
        with self.sim.lock:
            if self.nmt != 0x05:
                return
            self.n_syncs += 1
            if self.n_syncs == 1 and self.sim.args.stall_first_sync > 0:
                # The notifier thread stalls: every frame meanwhile waits in the socket.
                time.sleep(self.sim.args.stall_first_sync)
            self.sim.n_syncs_seen = max(self.sim.n_syncs_seen, self.n_syncs)
            self.sim.last_sync = time.monotonic()
            if self.state == OE:
                self.n_enabled_cycles += 1
            elif self.rpdo2_this_cycle and not (self.trace and self.trace[-1] in "eE"):
                # Not the SYNC right after the drive left operation enabled: the master
                # learns of that from this SYNC's statusword, so one RPDO2 may be on its way.
                self.rpdo2_not_enabled.append(self.n_syncs)
            # One letter per SYNC for failure messages: the state then, and whether the
            # cycle before it brought an RPDO2 (upper case) or not.
            letter = {OE: "e", SOD: "d", RTSO: "r", SO: "s", FRA: "x", FAULT: "f"}.get(self.state, "?")
            self.trace.append(letter.upper() if self.rpdo2_this_cycle else letter)
            self.rpdo2_this_cycle = 0
            if self.state == FRA:
                self.state = FAULT  # 14: the fault reaction is over at the next SYNC
            # The motor: a servo following 0x607A with a lag of 20 cycles.
            rate = self.sim.args.rate_hz
            step = (self.target - self.position) / 20.0
            self.position += step
            self.velocity = int(round(step * rate))
            fault = self.sim.args.fault_node == self.id and self.faulted_at is None
            if fault and self.n_enabled_cycles == self.sim.args.fault_at:
                self.raise_fault(0x5000)
            tpdo = self.node.tpdo
            mapped(tpdo[1], 0x6041).raw = self.statusword()
            mapped(tpdo[1], 0x6064).raw = int(self.position)
            tpdo[1].transmit()
            rated_ma = 10000
            current_q_permille = max(-32768, min(32767, int(self.uq_mv / 1000.0 * 1e6 / rated_ma)))
            mapped(tpdo[2], 0x606C).raw = self.velocity
            mapped(tpdo[2], 0x2001, 1).raw = 0
            mapped(tpdo[2], 0x2001, 2).raw = current_q_permille
            tpdo[2].transmit()
            content = (-1, self.error_code)
            if content != self.last_tpdo3:
                self.last_tpdo3 = content
                mapped(tpdo[3], 0x6061).raw = -1
                mapped(tpdo[3], 0x603F).raw = self.error_code
                tpdo[3].transmit()

    def on_rpdo(self, number, pdo_map):
        with self.sim.lock:
            if self.nmt != 0x05:
                self.dropped += 1  # CiA 301: PDOs only in operational
                return
            if number == 1:
                self.on_controlword(mapped(pdo_map, 0x6040).raw)
            elif number == 2:
                self.n_rpdo2 += 1
                if self.n_rpdo4:
                    self.n_rpdo2_with_target += 1
                self.rpdo2_this_cycle += 1
                self.max_rpdo2_per_cycle = max(self.max_rpdo2_per_cycle, self.rpdo2_this_cycle)
                if self.state == OE:
                    self.ud_mv = mapped(pdo_map, 0x2000, 1).raw
                    self.uq_mv = mapped(pdo_map, 0x2000, 2).raw
            elif number == 4:
                self.n_rpdo4 += 1
                if self.rpdo2_this_cycle:
                    self.rpdo4_before_rpdo2 = False
                self.target = mapped(pdo_map, 0x607A).raw
                self.targets.add(self.target)

    # -- CiA 402 --------------------------------------------------------------------------

    def on_controlword(self, controlword):
        rising = controlword & 0x80 and not self.controlword & 0x80
        self.controlword = controlword
        self.events.append(f"cw {controlword:#06x}")
        if self.state == FAULT:
            if rising:
                self.state = SOD  # 15
                self.error_code = self.error_register = 0
                self.sim.network.send_message(0x80 + self.id, bytes(8))  # EMCY error reset
                self.events.append("fault reset")
            return
        command = command_of(controlword)
        new = TRANSITIONS.get((self.state, command))
        if new == QSA:
            new = SOD  # quick stop option code 2: stop, then switch on disabled
        if new is not None:
            if new == OE and self.faulted_at is not None and self.recovered_at is None:
                self.recovered_at = self.n_syncs
                self.events.append("enabled again")
            if self.state == OE:
                self.uq_mv = self.ud_mv = 0
            self.state = new

    def raise_fault(self, code):
        self.state = FRA  # 13
        self.uq_mv = self.ud_mv = 0
        self.error_code = code
        self.error_register = 0x01
        self.faulted_at = self.n_syncs
        self.events.append(f"fault {code:#06x}")
        self.sim.network.send_message(
            0x80 + self.id, struct.pack("<HB5s", code, self.error_register, b""))


def enabled_gaps(trace):
    """Per enabled episode of a drive's SYNC trace (a run of e/E), how many SYNCs came
    before its first RPDO2; and the enabled SYNCs without one after it, in all."""
    delays, gaps = [], 0
    episode = ""
    for letter in trace + ".":
        if letter in "eE":
            episode += letter
            continue
        if episode:
            first = episode.find("E")
            delays.append(len(episode) if first < 0 else first)
            gaps += 0 if first < 0 else episode[first:].count("e")
            episode = ""
    return delays, gaps


class Drives:
    def __init__(self, args):
        self.args = args
        self.checks = Checks()
        self.lock = threading.RLock()
        self.recorder = Recorder()
        self.network = canopen.Network()
        self.network.listeners.append(self.recorder)
        self.network.connect(interface=args.interface, channel=args.iface)
        self.counter = Counter(self.network)
        self.n_syncs_seen = 0
        self.last_sync = None
        self.stalled_on_start = False
        self.drives = [Drive(self, node_id) for node_id in args.nodes]
        for drive in self.drives:
            drive.setup(self.network)

    def wait_for_end(self):
        start = time.monotonic()
        while time.monotonic() - start < self.args.timeout:
            time.sleep(0.1)
            with self.lock:
                idle = self.last_sync is not None and time.monotonic() - self.last_sync > self.args.idle_end
                if idle and self.n_syncs_seen >= self.args.cycles:
                    return True
        return False

    def check_boot(self, drive):
        """The master's boot of `drive`, after its last NMT reset communication."""
        events = drive.events
        resets = [i for i, e in enumerate(events) if e == "nmt 0x82"]
        if not self.checks.check(f"node {drive.id}: the master sent NMT reset communication", resets):
            return
        boot = events[resets[-1]:]
        if "fault 0x5000" in boot:
            boot = boot[:boot.index("fault 0x5000")]
        consumer = None
        for e in boot:
            if e.startswith("sdo 1016:1="):
                consumer = int(e.split("=")[1], 16)
        # The steps in this order; a master may repeat one that took long to answer (its
        # step timeout is 50 ms), so other events may come in between.
        want = ["nmt 0x82", "boot-up", "sdo 1017:0=0x32", f"sdo 1016:1={consumer or 0:#x}",
                "sdo 6060:0=-0x1", "nmt 0x01", "cw 0x0006", "cw 0x0007", "cw 0x000f"]
        rest = iter(boot)
        in_order = all(step in rest for step in want)
        start = boot.index("nmt 0x01") if "nmt 0x01" in boot else len(boot)
        self.checks.check(f"node {drive.id}: boot by the master in CiA 301/402 order",
                          in_order, f"events {boot}, want in this order {want}")
        self.checks.check(f"node {drive.id}: configured before NMT start, controlwords after it",
                          not any(e.startswith("sdo ") for e in boot[start:])
                          and not any(e.startswith("cw ") for e in boot[:start]),
                          f"events {boot}")
        self.checks.check(f"node {drive.id}: the master monitors its own heartbeat (0x1016:1 node 0x7F)",
                          consumer is not None and consumer >> 16 == MASTER_ID and consumer & 0xFFFF > 0,
                          f"0x1016:1 = {consumer}")

    def run(self):
        ended = self.wait_for_end()
        with self.lock:
            self.checks.check("SYNCs stopped after the run", ended,
                              f"{self.n_syncs_seen} SYNCs, want at least {self.args.cycles}, "
                              f"last {self.last_sync}")
            enabled_delays = {}
            for drive in self.drives:
                self.check_boot(drive)
                self.checks.equal(f"node {drive.id}: in operation enabled at the end", drive.state, OE)
                trace = "".join(drive.trace)
                self.checks.check(f"node {drive.id}: no RPDO2 in a cycle it was not enabled in",
                                  not drive.rpdo2_not_enabled,
                                  f"at SYNCs {drive.rpdo2_not_enabled}; per SYNC (state, upper case: "
                                  f"an RPDO2 came before it): {trace}")
                # Per enabled episode: the SYNCs before its first RPDO2 are the master's
                # confirmation (it learns of the enabled state from the statusword in the
                # TPDO answering the SYNC, so 1); after it, every enabled SYNC brings one.
                # A master that sends SYNCs faster than a drive answers them has the drive
                # answer each SYNC with an earlier one's state: our master in lockstep did
                # that in the boot, 10-18 SYNCs behind, on an emulated machine.
                delays, gaps = enabled_gaps(trace)
                enabled_delays[str(drive.id)] = delays
                self.checks.check(f"node {drive.id}: one RPDO2 per enabled cycle",
                                  drive.max_rpdo2_per_cycle == 1 and delays
                                  and max(delays) <= 3 and gaps <= 3,
                                  f"{drive.n_rpdo2} RPDO2 in {drive.n_enabled_cycles} enabled cycles, "
                                  f"at most {drive.max_rpdo2_per_cycle} in one, SYNCs before the "
                                  f"first per enabled episode {delays}, enabled without one after it "
                                  f"{gaps}; per SYNC: {trace}")
                # Once the controller answers (during the boot the voltages are zero and
                # there is no reference yet), a target with every voltage.
                self.checks.check(f"node {drive.id}: RPDO4 (target) before RPDO2 (voltage)",
                                  drive.rpdo4_before_rpdo2 and drive.n_rpdo4 > 0
                                  and drive.n_rpdo4 >= drive.n_rpdo2_with_target,
                                  f"{drive.n_rpdo4} RPDO4, {drive.n_rpdo2_with_target} RPDO2 "
                                  f"after the first RPDO4 ({drive.n_rpdo2} in all)")
                self.checks.equal(f"node {drive.id}: 0x607A carries the 1 mm reference",
                                  sorted(drive.targets), [10000])
                self.checks.equal(f"node {drive.id}: no RPDO outside operational", drive.dropped, 0)
                if drive.id == self.args.fault_node:
                    self.checks.check(f"node {drive.id}: faulted at cycle {self.args.fault_at}",
                                      drive.faulted_at is not None)
                    after = drive.events[drive.events.index("fault 0x5000"):] if drive.faulted_at else []
                    cws = [e for e in after if e.startswith("cw ")]
                    steps = []
                    for e in cws:
                        if not steps or steps[-1] != e:
                            steps.append(e)
                    self.checks.check(f"node {drive.id}: the master fault-resets with a rising bit 7, then enables",
                                      "fault reset" in after and steps[-3:] == ["cw 0x0006", "cw 0x0007", "cw 0x000f"]
                                      and any(int(e[3:], 16) & 0x80 for e in cws),
                                      f"after the fault: {after}")
                    took = (drive.recovered_at or 0) - (drive.faulted_at or 0)
                    self.checks.check(f"node {drive.id}: enabled again within 20 cycles", 0 < took <= 20,
                                      f"{took} cycles")
            beats = [t for t, c, d in self.recorder.since(0) if c == 0x700 + MASTER_ID]
            gaps = [(b - a) * 1000 for a, b in zip(beats, beats[1:])]
            mean = sum(gaps) / len(gaps) if gaps else 0
            self.checks.check("the master's heartbeat every 50 ms (give or take a lockstep cycle)",
                              len(gaps) >= 5 and 45 <= mean <= 120,
                              f"{len(beats)} heartbeats, mean gap {mean:.0f} ms")
            received = received_counts(self.recorder)
            summary = {
                "syncs": self.n_syncs_seen,
                "frames_sent": self.counter.sent,
                "frames_received": received,
                "master_heartbeats": len(beats),
                "sdo_writes": sum(1 for d in self.drives for e in d.events if e.startswith("sdo ")),
                "rpdo2": {str(d.id): d.n_rpdo2 for d in self.drives},
                "rpdo4": {str(d.id): d.n_rpdo4 for d in self.drives},
                "enabled_cycles": {str(d.id): d.n_enabled_cycles for d in self.drives},
                "faults": sum(1 for d in self.drives if d.faulted_at is not None),
                # Per node and enabled episode, the SYNCs before the master's first RPDO2:
                # how far behind the drive's state the master is (1 when it keeps up).
                "enabled_delays": enabled_delays,
            }
        self.network.disconnect()
        finish(self.checks, summary)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iface", default="vcan0")
    # python-can's "virtual" bus runs master.py against drives.py without a kernel bus.
    parser.add_argument("--interface", default="socketcan")
    parser.add_argument("--eds", required=True)
    parser.add_argument("--nodes", default="1,2", type=lambda s: [int(n) for n in s.split(",")])
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument("--cycles", type=int, required=True)
    parser.add_argument("--fault-node", type=int, default=0)
    parser.add_argument("--fault-at", type=int, default=100)
    parser.add_argument("--stall-on-start", type=float, default=0.0)
    parser.add_argument("--stall-first-sync", type=float, default=0.0)
    parser.add_argument("--idle-end", type=float, default=1.5)
    parser.add_argument("--timeout", type=float, default=120.0)
    Drives(parser.parse_args()).run()


if __name__ == "__main__":
    main()
