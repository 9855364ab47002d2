"""An independent CANopen master (python `canopen`) against can-bridge's drive-sim role.

usage: master.py --iface vcan0 --eds can-bridge/drive.eds --nodes 1,2 --rate-hz 1000
                 --cycles N [--short] [--rpdo-delay-ms MS]

The drive-sim must already run (with its plant-server, lockstep). The script is the NMT
master in place of can-bridge's master role and exercises, in order:

1. boot: NMT reset communication to all nodes, boot-up of each;
2. SDO: an expedited upload of every object of the EDS (value against the EDS default for
   everything that is not live process data, command byte against the EDS size), writes of
   every writable object read back, and the CiA 301 abort codes of bad requests;
3. PDO: the mapping read back over SDO equals the EDS; a write of it is refused (static);
4. NMT: heartbeat period (0x1017), states in heartbeats, PDOs only in operational, SDO
   silent in stopped, reset communication vs reset node (which areas are restored);
5. CiA 402 with canopen's BaseNode402 over controlword (RPDO1) and statusword (TPDO1):
   to operation enabled and through transitions 4, 5, 8, 9, 11, 12, 16, 15 (fault reset),
   controlword over SDO, an injected fault with its EMCY and error code;
6. heartbeat consumption: the drives fault when this master's heartbeat stops;
7. SYNC-driven cyclic exchange until the plant ends the run (the drive-sim's nodes then
   report NMT stopped): TPDO1/TPDO2 of every node per SYNC, RPDO4 and RPDO2 back.

With --short only 1, the PDO configuration read of 3, the enabling of 5 and 7 (the
exchange the candump replay case records).
"""

import argparse
import queue
import struct
import time

import canopen
from canopen.profiles.p402 import BaseNode402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from common import Checks, Counter, Recorder, finish, mapped, received_counts

MASTER_ID = 0x7F
# The objects whose value is process data or state, not a configured value: their upload is
# checked for size only.
LIVE = {(0x6041, 0), (0x6064, 0), (0x606C, 0), (0x2001, 1), (0x2001, 2)}
# Statusword states (CiA 402 masks, as canopen's State402.SW_MASK).
SW = {
    "SWITCH ON DISABLED": (0x4F, 0x40),
    "READY TO SWITCH ON": (0x6F, 0x21),
    "SWITCHED ON": (0x6F, 0x23),
    "OPERATION ENABLED": (0x6F, 0x27),
    "QUICK STOP ACTIVE": (0x6F, 0x07),
    "FAULT": (0x4F, 0x08),
}


def state_of(statusword):
    for name, (mask, value) in SW.items():
        if statusword & mask == value:
            return name
    return f"other {statusword:#06x}"


class Master:
    def __init__(self, args):
        self.args = args
        self.checks = Checks()
        self.recorder = Recorder()
        self.network = canopen.Network()
        self.network.listeners.append(self.recorder)
        self.network.connect(interface=args.interface, channel=args.iface)
        self.counter = Counter(self.network)
        # The emulated VM answers within milliseconds, but a scheduling stall can take a
        # good part of canopen's default timeouts (0.3 s for an SDO response, 0.2 s for a
        # TPDO, 0.8 s for a CiA 402 state change).
        canopen.sdo.SdoClient.RESPONSE_TIMEOUT = 2.0
        BaseNode402.TIMEOUT_CHECK_TPDO = 1.0
        BaseNode402.TIMEOUT_SWITCH_STATE_SINGLE = 1.5
        BaseNode402.TIMEOUT_SWITCH_STATE_FINAL = 4.0
        BaseNode402.TIMEOUT_RESET_FAULT = 0.5
        self.nodes = []
        for node_id in args.nodes:
            node = BaseNode402(node_id, args.eds)
            self.network.add_node(node)
            self.nodes.append(node)
        self.n_sdo_up = 0
        self.n_sdo_down = 0
        self.n_sdo_aborts = 0
        # Frames the drives must drop and count (RPDO outside operational, SDO in stopped).
        self.n_expected_drops = 0
        self.heartbeat = None
        self.n_heartbeats_started = 0
        self.cycles = 0
        self.positions = {}
        self.n_rpdos = 0
        self.n_with_counter = 0
        self.n_velocity_ok = 0

    # -- small helpers ------------------------------------------------------------------

    def check(self, name, ok, detail=""):
        return self.checks.check(name, ok, detail)

    def equal(self, name, got, want):
        return self.checks.equal(name, got, want)

    def start_heartbeat(self):
        """This master's heartbeat (node 127, operational) every 50 ms, from the kernel's
        broadcast manager."""
        self.heartbeat = self.network.send_periodic(0x700 + MASTER_ID, [0x05], 0.05)
        self.heartbeat_started = time.monotonic()

    def stop_heartbeat(self):
        if self.heartbeat is not None:
            self.heartbeat.stop()
            self.heartbeat = None
            self.n_heartbeats_started += int((time.monotonic() - self.heartbeat_started) / 0.05) + 1

    def wait_heartbeat(self, node, pred, start, timeout=2.0):
        return self.recorder.wait(
            lambda c, d: c == 0x700 + node.id and len(d) == 1 and pred(d[0]), start, timeout
        )

    def nmt(self, target, command):
        """NMT command `command` ('OPERATIONAL', 'RESET', ...) to one node or all (None)."""
        nmt = self.network.nmt if target is None else target.nmt
        nmt.state = command

    def raw_sdo(self, node, request):
        """One SDO request as bytes, the response as bytes (aborts included, not raised)."""
        node.sdo.responses.queue.clear()
        node.sdo.send_request(bytes(request))
        try:
            return node.sdo.responses.get(timeout=node.sdo.RESPONSE_TIMEOUT)
        except queue.Empty:
            return bytes(8)  # no response: every check on it fails, naming it

    def expect_abort(self, name, node, request, code):
        response = self.raw_sdo(node, request)
        self.n_sdo_aborts += 1
        ok = response[0] == 0x80 and response[1:4] == bytes(request[1:4])
        got = struct.unpack_from("<L", response, 4)[0]
        self.check(
            name,
            ok and got == code,
            f"response {response.hex()}: want abort {code:#010x} echoing {bytes(request[1:4]).hex()}",
        )

    def statusword(self, node):
        return node.sdo[0x6041].raw

    # -- 1. boot --------------------------------------------------------------------------

    def boot(self):
        start = self.recorder.mark()
        self.nmt(None, "RESET COMMUNICATION")
        for node in self.nodes:
            got = self.wait_heartbeat(node, lambda s: s == 0x00, start, 10.0)
            self.check(f"node {node.id}: boot-up after NMT reset communication", got is not None,
                       "no boot-up frame within 10 s")
        # After the boot-up a node is pre-operational: its next heartbeat says so.
        for node in self.nodes:
            got = self.wait_heartbeat(node, lambda s: True, self.recorder.mark(), 2.0)
            self.check(f"node {node.id}: pre-operational after boot-up",
                       got is not None and got[2][0] == 0x7F,
                       f"heartbeat {got and got[2].hex()}")

    # -- 2. SDO ---------------------------------------------------------------------------

    def variables(self, node):
        for obj in node.object_dictionary.values():
            if isinstance(obj, canopen.objectdictionary.ODVariable):
                yield obj
            else:
                yield from obj.values()

    def sdo_uploads(self):
        for node in self.nodes:
            for var in self.variables(node):
                index, sub = var.index, var.subindex
                request = [0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0]
                response = self.raw_sdo(node, request)
                self.n_sdo_up += 1
                size = len(var) // 8
                # Expedited upload response, size indicated: 0x43/0x47/0x4B/0x4F.
                want_cmd = 0x43 | (4 - size) << 2
                name = f"node {node.id}: upload {index:04X}:{sub}"
                if not self.check(name + " is expedited with the EDS size",
                                  response[0] == want_cmd and response[1:4] == bytes(request[1:4]),
                                  f"response {response.hex()}, want command {want_cmd:#04x}"):
                    continue
                value = var.decode_raw(response[4:4 + size])
                if (index, sub) not in LIVE:
                    self.equal(name + " equals the EDS default", value, var.default)
            # canopen's own typed access by name and by index.
            self.equal(f"node {node.id}: device type by name", node.sdo["Device type"].raw, 0x00020192)
            self.equal(f"node {node.id}: identity product code", node.sdo[0x1018][2].raw, 0x402)
            self.n_sdo_up += 2

    def sdo_downloads(self):
        # Every writable object of the EDS, written with canopen (which encodes by the EDS
        # type) and read back. 0x6040 and 0x2002 change the drive's state: tested in 5.
        values = {
            (0x1016, 1): MASTER_ID << 16 | 500,
            (0x1017, 0): 40,
            (0x2000, 1): 1234,
            (0x2000, 2): -1234,
            (0x605A, 0): 6,
            (0x6060, 0): -1,
            (0x607A, 0): -123456,
            (0x6071, 0): -250,
        }
        elsewhere = {(0x6040, 0), (0x2002, 0)}
        for node in self.nodes:
            writable = {(v.index, v.subindex) for v in self.variables(node) if v.writable}
            self.equal(f"node {node.id}: every writable EDS object is tested",
                       sorted(writable - elsewhere), sorted(values))
            for (index, sub), value in values.items():
                var = node.sdo[index][sub] if sub else node.sdo[index]
                var.raw = value
                self.n_sdo_down += 1
                self.equal(f"node {node.id}: {index:04X}:{sub} reads back what was written",
                           var.raw, value)
                self.n_sdo_up += 1
            for sub in (1, 2):
                node.sdo[0x2000][sub].raw = 0
                self.n_sdo_down += 1

        node = self.nodes[0]
        w = lambda index, sub, data: [0x23 | (4 - len(data)) << 2, index & 0xFF, index >> 8, sub,
                                      *data, *[0] * (4 - len(data))]
        self.expect_abort("write to read-only 6041 aborts 06010002", node, w(0x6041, 0, [0, 0]), 0x06010002)
        self.expect_abort("write to const 1000 aborts 06010002", node, w(0x1000, 0, [0, 0, 0, 0]), 0x06010002)
        self.expect_abort("upload of missing 1234 aborts 06020000", node, [0x40, 0x34, 0x12, 0, 0, 0, 0, 0], 0x06020000)
        self.expect_abort("write to missing 1234 aborts 06020000", node, w(0x1234, 0, [1]), 0x06020000)
        self.expect_abort("upload of missing 1018:9 aborts 06090011", node, [0x40, 0x18, 0x10, 9, 0, 0, 0, 0], 0x06090011)
        self.expect_abort("4 bytes to U16 1017 abort 06070012", node, w(0x1017, 0, [1, 0, 0, 0]), 0x06070012)
        self.expect_abort("2 bytes to U32 1016:1 abort 06070013", node, w(0x1016, 1, [1, 0]), 0x06070013)
        self.expect_abort("mode 6060 = 1 aborts 06090030", node, w(0x6060, 0, [1]), 0x06090030)
        self.expect_abort("quick stop option 605A = 3 aborts 06090030", node, w(0x605A, 0, [3, 0]), 0x06090030)
        self.expect_abort("ud 2000:1 = 400 V aborts 06090031", node, w(0x2000, 1, list(struct.pack("<i", 400000))), 0x06090031)
        self.expect_abort("ud 2000:1 = -400 V aborts 06090032", node, w(0x2000, 1, list(struct.pack("<i", -400000))), 0x06090032)
        self.expect_abort("1016:1 above its HighLimit aborts 06090031", node, w(0x1016, 1, [1, 0, 0, 1]), 0x06090031)
        self.expect_abort("unknown command specifier 7 aborts 05040001", node, [0xE0, 0x17, 0x10, 0, 0, 0, 0, 0], 0x05040001)
        # Absent objects (docs/can.md, deviations): the predefined connection set only, one
        # heartbeat consumer, the fixed reaction to a communication loss.
        for index, sub in ((0x1005, 0), (0x1014, 0), (0x1019, 0), (0x6007, 0)):
            self.expect_abort(f"{index:04X} is absent: 06020000", node,
                              [0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0], 0x06020000)
        self.expect_abort("one heartbeat consumer: 1016:2 aborts 06090011", node,
                          [0x40, 0x16, 0x10, 2, 0, 0, 0, 0], 0x06090011)
        # The fixed PDO set: communication and mapping parameters are read-only.
        self.expect_abort("TPDO1 transmission type 1800:2 is read-only: 06010002", node,
                          w(0x1800, 2, [0xFE]), 0x06010002)
        self.expect_abort("RPDO2 COB-ID 1401:1 is read-only: 06010002", node,
                          w(0x1401, 1, list(struct.pack("<I", 0x80000302))), 0x06010002)
        self.expect_abort("TPDO1 mapping 1A00:1 is read-only: 06010002", node,
                          w(0x1A00, 1, list(struct.pack("<I", 0x60410010))), 0x06010002)
        # Expedited download without the size indicated (0x22): the object's size is used.
        response = self.raw_sdo(node, [0x22, 0x17, 0x10, 0, 0x32, 0, 0, 0])
        self.n_sdo_down += 1
        self.equal("download 0x22 (size not indicated) is acknowledged", response[:4].hex(), "60171000")
        self.equal("and wrote 1017", node.sdo[0x1017].raw, 0x32)
        self.n_sdo_up += 1
        # Segmented and block transfers: docs/can.md, deviation (no object is longer than
        # 4 bytes, so every object is reachable expedited).
        def refused(name, transfer):
            try:
                transfer()
                self.check(name, False, "accepted")
            except SdoAbortedError as e:
                self.equal(name, e.code, 0x05040001)
            except SdoCommunicationError as e:
                self.check(name, False, str(e))
            self.n_sdo_aborts += 1

        def block_upload():
            with node.sdo.open(0x1018, 1, "rb", block_transfer=True) as stream:
                stream.read()

        refused("segmented download initiate aborts 05040001",
                lambda: node.sdo.download(0x1017, 0, b"\x28\x00", force_segment=True))
        refused("block upload initiate aborts 05040001", block_upload)
        # A client's abort gets no answer (CiA 301 7.2.4.3.17).
        node.sdo.responses.queue.clear()
        node.sdo.send_request(bytes([0x80, 0x17, 0x10, 0, 0, 0, 0x04, 0x05]))
        time.sleep(0.3)
        self.check("a client abort gets no response", node.sdo.responses.empty(),
                   f"got {not node.sdo.responses.empty() and node.sdo.responses.get().hex()}")
        node.sdo[0x1017].raw = 40
        self.n_sdo_down += 1

    # -- 3. NMT ---------------------------------------------------------------------------

    def heartbeat_period(self):
        for node in self.nodes:
            t0 = time.time()
            time.sleep(0.9)  # 0.6 s of heartbeats, and time for python to take them in
            beats = [t for t, c, d in self.recorder.since(0)
                     if c == 0x700 + node.id and t0 <= t <= t0 + 0.6]
            gaps = [(b - a) * 1000 for a, b in zip(beats, beats[1:])]
            mean = sum(gaps) / len(gaps) if gaps else 0
            self.check(f"node {node.id}: heartbeat every 40 ms as written to 1017",
                       len(gaps) >= 8 and 30 <= mean <= 60 and max(gaps) < 150,
                       f"{len(beats)} heartbeats in 0.6 s, gaps {[round(g) for g in gaps]} ms")

    def state_in_heartbeat(self, node, state, name):
        got = self.wait_heartbeat(node, lambda s: s == state, self.recorder.mark(), 2.0)
        return self.check(f"node {node.id}: heartbeat reports {name}", got is not None,
                          f"no heartbeat with state {state:#04x} within 2 s")

    def tpdos_after_sync(self, wait=0.3):
        start = self.recorder.mark()
        sent_at = time.time()
        self.network.sync.transmit()
        time.sleep(wait)
        return {c for t, c, _ in self.recorder.since(start) if 0x180 <= c < 0x500 and t >= sent_at}

    def nmt_states(self):
        one, two = self.nodes[0], self.nodes[1]
        for node in self.nodes:
            self.state_in_heartbeat(node, 0x7F, "pre-operational")
        self.equal("no TPDO at a SYNC in pre-operational", self.tpdos_after_sync(), set())
        # An RPDO in pre-operational is dropped (counted by the drive): the controlword
        # does not switch the drive.
        mapped(one.rpdo[1], 0x6040).raw = 0x06
        one.rpdo[1].transmit()
        self.n_expected_drops += 1
        time.sleep(0.1)
        self.equal("an RPDO in pre-operational is not applied",
                   state_of(self.statusword(one)), "SWITCH ON DISABLED")

        self.nmt(one, "OPERATIONAL")
        self.state_in_heartbeat(one, 0x05, "operational after NMT start")
        self.state_in_heartbeat(two, 0x7F, "still pre-operational (start was for node 1 only)")
        n = one.id
        self.equal("a SYNC gets TPDO1, TPDO2 and (first after start) TPDO3 of the started node only",
                   self.tpdos_after_sync(), {0x180 + n, 0x280 + n, 0x380 + n})
        self.equal("TPDO3 (type 0) only when it changed", self.tpdos_after_sync(), {0x180 + n, 0x280 + n})

        self.nmt(one, "STOPPED")
        self.state_in_heartbeat(one, 0x04, "stopped")
        self.equal("no TPDO in stopped", self.tpdos_after_sync(), set())
        saved = one.sdo.RESPONSE_TIMEOUT
        one.sdo.RESPONSE_TIMEOUT = 0.5
        try:
            one.sdo[0x1000].raw
            self.check("SDO is not served in stopped", False, "answered")
        except SdoCommunicationError:
            self.check("SDO is not served in stopped", True)
        # The request, its retry-less abort by canopen's client: both dropped and counted.
        self.n_expected_drops += 2
        one.sdo.RESPONSE_TIMEOUT = saved

        self.nmt(None, "PRE-OPERATIONAL")
        for node in self.nodes:
            self.state_in_heartbeat(node, 0x7F, "pre-operational after NMT enter pre-operational to all")

        # Reset communication restores 0x1000..0x1FFF only; reset node everything.
        start = self.recorder.mark()
        self.nmt(one, "RESET COMMUNICATION")
        self.check("boot-up after reset communication",
                   self.wait_heartbeat(one, lambda s: s == 0, start, 5.0) is not None)
        self.equal("reset communication restores 1017", one.sdo[0x1017].raw, 100)
        self.equal("reset communication keeps 605A (application area)", one.sdo[0x605A].raw, 6)
        start = self.recorder.mark()
        self.nmt(one, "RESET")
        self.check("boot-up after reset node",
                   self.wait_heartbeat(one, lambda s: s == 0, start, 5.0) is not None)
        self.equal("reset node restores 605A", one.sdo[0x605A].raw, 2)
        self.equal("reset node restores 6071", one.sdo[0x6071].raw, 0)
        self.n_sdo_up += 4
        # The same for node 2, by a reset node to all.
        start = self.recorder.mark()
        self.nmt(None, "RESET")
        for node in self.nodes:
            self.check(f"node {node.id}: boot-up after reset node to all",
                       self.wait_heartbeat(node, lambda s: s == 0, start, 5.0) is not None)
        self.equal("node 2: reset node restores 1017", two.sdo[0x1017].raw, 100)
        self.n_sdo_up += 1

    # -- 4. PDO ---------------------------------------------------------------------------

    def pdo_mapping(self):
        def layout(pdo_maps):
            return {
                n: (m.cob_id, m.enabled, m.rtr_allowed, m.trans_type,
                    [(v.index, v.subindex, v.length) for v in m.map])
                for n, m in pdo_maps.map.items()
            }

        # The EDS's own configuration, on a network that is not connected (a PDO read
        # from the dictionary subscribes its maps).
        offline = canopen.Network()
        for node in self.nodes:
            reference = BaseNode402(node.id, self.args.eds)
            offline.add_node(reference)
            for name in ("rpdo", "tpdo"):
                ours = getattr(node, name)
                eds = getattr(reference, name)
                ours.read()  # over SDO: 0x1400.. / 0x1800.. and 0x1600.. / 0x1A00..
                eds.read(from_od=True)
                self.n_sdo_up += sum(3 + len(m.map) for m in ours.map.values())
                self.equal(f"node {node.id}: {name.upper()} configuration read over SDO equals the EDS",
                           layout(ours), layout(eds))
            # The documented layout (docs/can.md frame table).
            n = node.id
            self.equal(f"node {node.id}: TPDO1 is statusword + position at 0x180+n every SYNC",
                       layout(node.tpdo)[1], (0x180 + n, True, False, 1,
                                              [(0x6041, 0, 16), (0x6064, 0, 32)]))
            self.equal(f"node {node.id}: RPDO2 is ud + uq at 0x300+n",
                       layout(node.rpdo)[2], (0x300 + n, True, True, 255,
                                              [(0x2000, 1, 32), (0x2000, 2, 32)]))
            self.equal(f"node {node.id}: TPDO4 is not valid", layout(node.tpdo)[4][1], False)
        # Static mapping: a write of the configuration is refused (read-only).
        try:
            self.nodes[0].tpdo[1].save()
            self.check("PDO configuration is read-only (static mapping)", False, "write accepted")
        except SdoAbortedError as e:
            self.equal("PDO configuration is read-only (static mapping)", e.code, 0x06010002)
        self.n_sdo_aborts += 1

    # -- 5. CiA 402 -----------------------------------------------------------------------

    def statuswords(self, node, start):
        return [struct.unpack_from("<H", d)[0] for _, c, d in self.recorder.since(start)
                if c == 0x180 + node.id and len(d) == 6]

    def fresh_state(self, node):
        """The state of a statusword sent after now (canopen's `state` is the last TPDO1)."""
        node.check_statusword(2.0)
        node.check_statusword(2.0)
        return node.state

    def to_state(self, node, state):
        try:
            node.state = state
        except RuntimeError as e:
            self.check(f"node {node.id}: to {state}", False, f"{e}; statusword {node.statusword:#06x}")
            return False
        return self.equal(f"node {node.id}: to {state}", node.state, state)

    def enable_all(self):
        self.nmt(None, "OPERATIONAL")
        for node in self.nodes:
            self.state_in_heartbeat(node, 0x05, "operational")
            node.setup_402_state_machine(read_pdos=False)
        # BaseNode402 waits for a TPDO1 after every controlword: SYNC every 10 ms.
        self.network.sync.start(0.01)
        for node in self.nodes:
            start = self.recorder.mark()
            if self.to_state(node, "OPERATION ENABLED"):
                seen = []
                for sw in self.statuswords(node, start):
                    if not seen or state_of(sw) != seen[-1]:
                        seen.append(state_of(sw))
                self.equal(f"node {node.id}: shutdown, switch on, enable operation pass through the CiA 402 states",
                           seen[-3:], ["READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"])

    def cia402(self):
        node = self.nodes[0]
        n = node.id
        self.to_state(node, "SWITCHED ON")         # 5: disable operation
        self.to_state(node, "OPERATION ENABLED")   # 4
        self.to_state(node, "READY TO SWITCH ON")  # 8: shutdown
        self.to_state(node, "OPERATION ENABLED")   # 3 + 4
        self.to_state(node, "SWITCH ON DISABLED")  # 9: disable voltage
        self.to_state(node, "OPERATION ENABLED")   # 2, 3, 4
        # Quick stop option code 6: stay in quick stop active; enable operation (16).
        node.sdo[0x605A].raw = 6
        self.to_state(node, "QUICK STOP ACTIVE")   # 11
        self.to_state(node, "OPERATION ENABLED")   # 16
        # Option code 2: quick stop active, then switch on disabled (12) after the stop hold.
        node.sdo[0x605A].raw = 2
        self.n_sdo_down += 2
        node.controlword = 0x02
        deadline = time.monotonic() + 1.0
        while state_of(node.statusword) != "SWITCH ON DISABLED" and time.monotonic() < deadline:
            node.check_statusword(1.0)
        self.equal("quick stop with option 2 ends in switch on disabled", state_of(node.statusword),
                   "SWITCH ON DISABLED")
        self.to_state(node, "OPERATION ENABLED")
        # The controlword over SDO works as over RPDO1.
        node.sdo[0x6040].raw = 0x07
        node.check_statusword(1.0)
        node.check_statusword(1.0)
        self.equal("controlword 0x07 over SDO: switched on", state_of(self.statusword(node)), "SWITCHED ON")
        node.sdo[0x6040].raw = 0x0F
        node.check_statusword(1.0)
        node.check_statusword(1.0)
        self.equal("controlword 0x0F over SDO: operation enabled", state_of(self.statusword(node)),
                   "OPERATION ENABLED")
        self.n_sdo_down += 2
        self.n_sdo_up += 2
        # canopen's BaseNode402.op_mode would wait for a TPDO with 0x6061 (TPDO3) at every
        # read, since it takes transmission type 0 for periodic; it is sent when it changes
        # (CiA 301 acyclic synchronous). Over SDO: the manufacturer-specific -1.
        self.equal("mode of operation display 6061 over SDO", node.sdo[0x6061].raw, -1)
        self.n_sdo_up += 1

        # An injected fault (0x2002): EMCY with the code, fault, error code in 603F and TPDO3.
        start = self.recorder.mark()
        node.sdo[0x2002].raw = 0xFF01
        self.n_sdo_down += 1
        emcy = self.recorder.wait(lambda c, d: c == 0x80 + n and d[:2] == b"\x01\xff", start, 2.0)
        self.check("an injected fault sends EMCY 0xFF01", emcy is not None and emcy[2][2] == 0x01,
                   f"EMCY {emcy and emcy[2].hex()} (want error register 0x01)")
        deadline = time.monotonic() + 1.0
        while state_of(node.statusword) != "FAULT" and time.monotonic() < deadline:
            node.check_statusword(1.0)
        self.equal("the drive is in fault", state_of(node.statusword), "FAULT")
        tpdo3 = self.recorder.wait(lambda c, d: c == 0x380 + n, start, 1.0)
        self.equal("TPDO3 carries mode -1 and error code 0xFF01", tpdo3 and tpdo3[2].hex(), "ff01ff")
        self.equal("603F holds the error code", node.sdo[0x603F].raw, 0xFF01)
        self.equal("1001 says generic error", node.sdo[0x1001].raw, 0x01)
        self.n_sdo_up += 2
        self.state_in_heartbeat(node, 0x05, "operational through an external fault")
        start = self.recorder.mark()
        node.reset_from_fault()
        self.equal(f"node {n}: fault reset to operation enabled", state_of(self.statusword(node)),
                   "OPERATION ENABLED")
        reset = self.recorder.wait(lambda c, d: c == 0x80 + n, start, 1.0)
        self.equal("fault reset sends EMCY 0x0000", reset and reset[2][:3].hex(), "000000")
        self.equal("603F cleared", node.sdo[0x603F].raw, 0)
        self.n_sdo_up += 1

    # -- 6. heartbeat consumption -----------------------------------------------------------

    def heartbeat_loss(self):
        one, two = self.nodes[0], self.nodes[1]
        # Node 2 monitors this master at 150 ms, node 1 at its default (0x1016:1 in the EDS,
        # 300 ms, restored by the reset node).
        two.sdo[0x1016][1].raw = MASTER_ID << 16 | 150
        self.n_sdo_down += 1
        self.equal("node 1 monitors the master at the EDS default",
                   one.sdo[0x1016][1].raw, MASTER_ID << 16 | 300)
        self.n_sdo_up += 1
        time.sleep(0.5)
        self.check("no heartbeat fault while the master's heartbeat runs",
                   not [f for f in self.recorder.since(0) if f[1] in (0x81, 0x82) and f[2][:2] == b"\x30\x81"])
        start = self.recorder.mark()
        stopped = time.time()
        self.stop_heartbeat()
        for node, timeout_ms in ((two, 150), (one, 300)):
            emcy = self.recorder.wait(lambda c, d, n=node.id: c == 0x80 + n and d[:2] == b"\x30\x81", start, 2.0)
            if not self.check(f"node {node.id}: EMCY 0x8130 when the master's heartbeat stops", emcy is not None):
                continue
            latency_ms = (emcy[0] - stopped) * 1000
            self.check(f"node {node.id}: detected {timeout_ms} ms after the last heartbeat",
                       timeout_ms - 60 <= latency_ms <= timeout_ms + 300,
                       f"{latency_ms:.0f} ms after the producer stopped (50 ms period)")
            self.equal(f"node {node.id}: EMCY names master 0x7F, error register generic + communication",
                       (emcy[2][3], emcy[2][2]), (MASTER_ID, 0x11))
            self.state_in_heartbeat(node, 0x7F, "pre-operational after the heartbeat loss")
        self.start_heartbeat()
        self.relax_consumers()
        self.nmt(None, "OPERATIONAL")
        for node in self.nodes:
            self.state_in_heartbeat(node, 0x05, "operational again")
            self.equal(f"node {node.id}: in fault after the heartbeat loss", self.fresh_state(node), "FAULT")
            node.reset_from_fault()
            self.equal(f"node {node.id}: operation enabled after the heartbeat fault",
                       state_of(self.statusword(node)), "OPERATION ENABLED")
            self.n_sdo_up += 1

    def relax_consumers(self):
        """Monitor this master's heartbeat with 2 s: under TCG on a loaded host the whole VM
        stalls for a few hundred milliseconds now and then, longer than 150 or 300 ms."""
        for node in self.nodes:
            node.sdo[0x1016][1].raw = MASTER_ID << 16 | 2000
            self.n_sdo_down += 1

    # -- 7. cyclic exchange ---------------------------------------------------------------

    def cyclic(self):
        self.network.sync.stop()
        time.sleep(0.2)
        rate = self.args.rate_hz
        want = {0x180 + n.id for n in self.nodes} | {0x280 + n.id for n in self.nodes}
        stopped_ids = {0x700 + n.id for n in self.nodes}
        last = {}
        n_velocity_ok = 0
        first_bad = None
        n_rpdos = 0
        n_with_counter = 0
        ended = False
        since_start = self.recorder.mark()

        def run_ended():
            """Every node reported NMT stopped in a heartbeat since the cyclic phase began."""
            return all(self.recorder.since(since_start, lambda c, d, i=i: c == i and d == b"\x04")
                       for i in stopped_ids)

        k = 0
        while not ended and k < self.args.cycles + 20:
            start = self.recorder.mark()
            # The second half with the SYNC counter (1..240).
            counter = (k % 240) + 1 if k >= self.args.cycles // 2 else None
            n_with_counter += counter is not None
            # Only a TPDO the kernel received after this SYNC answers it (python may still
            # be working through frames that came before).
            sent_at = time.time()
            self.network.sync.transmit(counter)
            got = {}
            deadline = time.monotonic() + 10.0
            while set(got) != want and time.monotonic() < deadline:
                # The plant may have ended the run with the last cycle's RPDOs, before this
                # SYNC went out: the drive-sim's NMT-stopped heartbeats then came before it.
                if run_ended():
                    ended = True
                    break
                frame = self.recorder.wait(lambda c, d: c in want or c in stopped_ids, start, 1.0,
                                           after=sent_at)
                if frame is None:
                    continue
                start = frame[3]
                if frame[1] in stopped_ids:
                    continue
                got[frame[1]] = frame[2]
            if ended:
                break
            if set(got) != want:
                self.check(f"cycle {k}: TPDO1 and TPDO2 of every node", False,
                           f"got {sorted(hex(c) for c in got)} within 10 s")
                break
            if self.args.rpdo_delay_ms:
                time.sleep(self.args.rpdo_delay_ms / 1000.0)
            for node in self.nodes:
                sw, pos = struct.unpack("<Hi", got[0x180 + node.id])
                vel, cur_d, cur_q = struct.unpack("<ihh", got[0x280 + node.id])
                if state_of(sw) != "OPERATION ENABLED" and first_bad is None:
                    first_bad = f"cycle {k} node {node.id}: statusword {sw:#06x}"
                # 0x606C is the encoder's counts over the plant's time step.
                if node.id in last:
                    expect = (pos - last[node.id]) * rate
                    if abs(vel - expect) <= 2:
                        n_velocity_ok += 1
                    elif first_bad is None:
                        first_bad = f"cycle {k} node {node.id}: velocity {vel} counts/s, positions say {expect}"
                last[node.id] = pos
                self.positions.setdefault(node.id, []).append((pos, vel))
                uq_mv = 1000 if k < 30 else -1000 if k < 60 else 0
                mapped(node.rpdo[4], 0x607A).raw = 10 * k
                node.rpdo[4].transmit()
                mapped(node.rpdo[2], 0x2000, 1).raw = 0
                mapped(node.rpdo[2], 0x2000, 2).raw = uq_mv
                node.rpdo[2].transmit()
                n_rpdos += 2
            k += 1
        self.cycles = k
        self.check("the drive-sim ended the run: every node reported NMT stopped", ended,
                   f"after {k} cycles")
        self.equal("cycles exchanged until the plant ended the run", k, self.args.cycles)
        self.check("every TPDO1 said operation enabled and every velocity matched the positions",
                   first_bad is None, first_bad or "")
        for node in self.nodes:
            trace = self.positions.get(node.id, [])
            if len(trace) >= 60:
                self.check(f"node {node.id}: +1 V on uq speeds the axis up, -1 V slows it down",
                           trace[29][1] > trace[1][1] and trace[59][1] < trace[29][1],
                           f"velocities at cycles 1, 29, 59: {trace[1][1]}, {trace[29][1]}, {trace[59][1]}")
        self.n_rpdos, self.n_with_counter, self.n_velocity_ok = n_rpdos, n_with_counter, n_velocity_ok

    def read_pdo_configuration(self):
        for node in self.nodes:
            node.tpdo.read()
            node.rpdo.read()

    def run(self):
        self.start_heartbeat()
        if self.args.short:
            phases = [self.boot, self.relax_consumers, self.read_pdo_configuration,
                      self.enable_all, self.cyclic]
        else:
            phases = [self.boot, self.sdo_uploads, self.sdo_downloads, self.pdo_mapping,
                      self.heartbeat_period, self.nmt_states, self.enable_all, self.cia402,
                      self.heartbeat_loss, self.cyclic]
        seconds = {}
        for phase in phases:
            started = time.monotonic()
            phase()
            seconds[phase.__name__] = round(time.monotonic() - started, 2)
        self.stop_heartbeat()
        received = received_counts(self.recorder)
        summary = {
            "sdo_uploads": self.n_sdo_up,
            "sdo_downloads": self.n_sdo_down,
            "sdo_aborts": self.n_sdo_aborts,
            "frames_sent": self.counter.sent,
            "frames_received": received,
            "heartbeats_sent": self.n_heartbeats_started,
            "emcy_received": received.get("emcy", 0),
            "cycles": self.cycles,
            "syncs_with_counter": self.n_with_counter,
            "rpdos_in_cycles": self.n_rpdos,
            "velocities_checked": self.n_velocity_ok,
            "expected_drops": self.n_expected_drops,
            "final_positions": {str(k): v[-1][0] for k, v in self.positions.items()},
            "phase_s": seconds,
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
    parser.add_argument("--rate-hz", type=float, required=True)
    parser.add_argument("--cycles", type=int, required=True)
    parser.add_argument("--short", action="store_true")
    # A pause between a cycle's TPDOs and its RPDOs (for a log that is replayed later).
    parser.add_argument("--rpdo-delay-ms", type=float, default=0.0)
    Master(parser.parse_args()).run()


if __name__ == "__main__":
    main()
