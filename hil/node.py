"""The master and slave nodes: thin real-time shells around the sites of :mod:`hil.control.site`.

Each tick of a node's fixed-rate loop reads the newest reply and force reading of its CAN device,
steps its site (the same object the reference simulator steps), commands the motor torque and
publishes its sample to the other site through the relay. Samples from the other site arrive on
Zenoh's thread and go into the site's newest-sample-wins receiver; a payload that fails
validation is counted and dropped with a rate-limited log line.

Everything else the node produces -- its telemetry every tick, its loop timing, the link samples
it received (as received, malformed ones too) and every frame on its site's CAN bus -- goes into
its :class:`~hil.observe.ObserverStream`, which puts one batch every 20 ms right after the
tick's control sample: one Zenoh wake-up per tick, whatever the observers want.
"""

from __future__ import annotations

import logging
import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil import assembly
from hil.errors import DecodeError
from hil.messages import DeviceStats, MasterSample, RelayEvent, SlaveSample, decoder, encode
from hil.rt import RateLoop, tune_process
from hil.scenario import Scenario
from hil.transport import StopFlag, ZenohNode, ZenohOptions

log = logging.getLogger(__name__)


class RateLimitedLog:
    """Log at most one line per ``interval`` seconds, saying how many were suppressed."""

    def __init__(self, logger: logging.Logger, interval: float = 1.0):
        self.logger = logger
        self.interval = interval
        self._last = -math.inf
        self._suppressed = 0

    def warning(self, msg: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self._last < self.interval:
            self._suppressed += 1
            return
        if self._suppressed:
            msg += f" ({self._suppressed} similar messages suppressed)"
        self._suppressed = 0
        self._last = now
        self.logger.warning(msg, *args)


class GroundTruth:
    """The relay's applied delays by sequence number (first delivered copy), for the oracle estimator."""

    def __init__(self, keep: int = 50_000):
        self.keep = keep
        self.delays: dict[str, OrderedDict[int, int]] = {"m2s": OrderedDict(), "s2m": OrderedDict()}
        self._decode = decoder(RelayEvent).decode

    def on_event(self, _suffix: str, payload: bytes, _recv_ns: int) -> None:
        try:
            ev = self._decode(payload)
        except Exception:
            return
        if ev.dropped or ev.corrupted or ev.t_out_ns is None:
            return
        table = self.delays[ev.direction]
        if ev.seq not in table:
            table[ev.seq] = ev.delay_ns
            if len(table) > self.keep:
                table.popitem(last=False)

    def round_trip(self, s2m_seq: int, m2s_seq: int) -> float | None:
        a = self.delays["s2m"].get(s2m_seq)
        b = self.delays["m2s"].get(m2s_seq)
        return None if a is None or b is None else (a + b) * 1e-9


@dataclass
class NodeOptions:
    """What ``hil master``/``hil slave`` need besides the scenario."""

    can: str
    zenoh: ZenohOptions
    params: Path | None = None
    rate: float | None = None
    duration: float | None = None
    realtime: bool = True
    cpu: int | None = None
    oracle: bool = False
    capture_can: bool = True  # the site's CAN frames into the observer stream


class Node:
    """Shared shell of the master and slave nodes."""

    role = "abstract"
    rx_suffix = ""
    tx_suffix = ""
    rx_type: type = object

    def __init__(self, scen: Scenario, opts: NodeOptions):
        self.scen = scen
        self.opts = opts
        self.rate = opts.rate or scen.spec.rate
        self.malformed_log = RateLimitedLog(log)
        self.arm = scen.master_arm if self.role == "master" else scen.slave_arm
        self.site = self.build_site()
        from hil.observe import NullObserver

        self.observer: Any = NullObserver()  # run() replaces it with a publishing stream

    def build_site(self) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def device_specs(self):
        from hil.models.devices import load_device

        device = load_device(self.opts.params) if self.opts.params else self.arm.device
        return device.motor, device.force_sensor

    def on_sample(self, _suffix: str, payload: bytes, recv_ns: int) -> None:
        self.observer.message(self.rx_suffix, recv_ns, payload)
        try:
            sample = self._decode(payload)
        except Exception as exc:  # msgspec errors: malformed JSON or failed validation
            self.site.receiver.malformed()
            self.malformed_log.warning("%s: dropped a malformed %s payload (%d bytes): %s", self.role,
                                       self.rx_suffix, len(payload), DecodeError(str(exc)))
            return
        self.site.receiver.offer(sample, recv_ns)

    def run(self, stop: StopFlag) -> int:
        from hil.can.bus import echoes_own_frames, open_bus
        from hil.can.client import MotorClient
        from hil.observe import open_stream

        rt_note = tune_process(realtime=self.opts.realtime, cpu=self.opts.cpu)
        motor, force = self.device_specs()
        self._decode = decoder(self.rx_type).decode
        loop = RateLoop(self.rate, self.role, realtime_note=rt_note, align=True)
        deadline = None
        if self.opts.duration is not None:
            deadline = time.monotonic() + self.opts.duration
        with ZenohNode(self.opts.zenoh, self.role) as zn:
            self.observer = obs = open_stream(zn, self.role)
            site_name = self.role
            on_frame = (lambda log_ns, msg: obs.frame(site_name, log_ns, msg)) if self.opts.capture_can else None
            # no reader thread: each tick polls the frames that arrived since the last one
            with open_bus(self.opts.can) as bus:
                echoes_own = echoes_own_frames(self.opts.can, bus)
                with MotorClient(bus, motor, force, start=False, on_frame=on_frame, echoes_own=echoes_own) as client:
                    return self._run(stop, zn, obs, client, loop, rt_note, deadline)

    def _run(self, stop: StopFlag, zn: ZenohNode, obs: Any, client: Any, loop: RateLoop, rt_note: str,
             deadline: float | None) -> int:
        tx = zn.publisher(self.tx_suffix, control=True)
        zn.subscribe(self.rx_suffix, self.on_sample)
        self.extra_subscriptions(zn)
        # alive from here, before the handshake: hil run starts the devices only once both
        # nodes are up (and already real-time), so the devices' loops cannot starve their start
        zn.declare_alive()
        try:
            if not self.handshake(client, stop):
                return 0
            log.info("%s node running at %g Hz on %s (%s)", self.role, self.rate, self.opts.can, rt_note)
            report_every = max(1, int(round(self.rate)))
            self.watch = DeviceWatch(client, self.role)
            step = self.make_step(client, tx, obs)
            wall = time.time_ns
            timing_topic = f"{self.role}/timing"

            def device_stats() -> DeviceStats:
                c = client.counters
                return DeviceStats(frames=c["frames"], replies=c["replies"], force_frames=c["force_frames"],
                                   malformed=c["malformed"], unknown_id=c["unknown_id"], faults=c["faults"],
                                   losses=self.watch.losses, lost=self.watch.lost)

            def body(k: int, _deadline: int) -> None:
                step(wall())
                if k % report_every == report_every - 1:
                    now = wall()
                    obs.message(timing_topic, now, encode(loop.timing(now, self.site.receiver.stats,
                                                                       device_stats())))

            def should_stop() -> bool:
                return stop.is_set() or (deadline is not None and time.monotonic() >= deadline)

            try:
                loop.run(body, should_stop)
            finally:
                client.command_torque(0.0)
                client.exit_motor_mode()
                now = wall()
                obs.message(timing_topic, now, encode(loop.timing(now, self.site.receiver.stats, device_stats())))
        finally:
            obs.close()
        st = self.site.receiver.stats
        log.info("%s node stopped after %d ticks: %d overruns, rx accepted %d, reordered %d, duplicate %d, "
                 "malformed %d, stale events %d; %d observer batches (largest %d bytes)", self.role, loop.ticks,
                 loop.overruns, st.accepted, st.reordered, st.duplicate, st.malformed, st.stale_events,
                 obs.batches, obs.largest)
        return 0

    def extra_subscriptions(self, zn: ZenohNode) -> None:
        pass

    def handshake(self, client: Any, stop: StopFlag, *, wait: float = 60.0) -> bool:
        """Enter motor mode, repeating until the driver answers (it may still be starting)."""
        end = time.monotonic() + wait
        warned = False
        while not stop.is_set():
            before = client.latest_reply.count if client.latest_reply is not None else -1
            client.enter_motor_mode()
            if client.wait_reply(after=before, timeout=0.2) is not None:
                log.info("%s: motor driver answered; in motor mode", self.role)
                return True
            if not warned:
                log.info("%s: waiting for the motor driver on %s", self.role, self.opts.can)
                warned = True
            if time.monotonic() > end:
                from hil.errors import TransportError

                raise TransportError(f"no reply from the {self.role} motor driver on {self.opts.can} within "
                                     f"{wait:.0f} s; is `hil device --role {self.role}` running on that bus?")
        return False

    def make_step(self, client: Any, tx: Any, obs: Any):  # pragma: no cover - overridden
        raise NotImplementedError


class DeviceWatch:
    """Notices a silent motor driver and re-enters motor mode once it answers again.

    A driver that restarts comes back out of motor mode and would ignore every command.
    """

    def __init__(self, client: Any, role: str, silent_ns: int = 200_000_000):
        self.client = client
        self.role = role
        self.silent_ns = silent_ns
        self.lost = False
        self.losses = 0
        self._knocked = 0

    def check(self, now_ns: int, reply: Any) -> None:
        if reply is None:
            return
        silent = now_ns - reply.recv_ns > self.silent_ns
        if silent and not self.lost:
            self.lost = True
            self.losses += 1
            log.warning("%s: motor driver silent for %.0f ms", self.role, (now_ns - reply.recv_ns) / 1e6)
        elif self.lost and not silent:
            self.lost = False
            log.warning("%s: motor driver answers again; re-entering motor mode", self.role)
            self.client.enter_motor_mode()
        elif self.lost and now_ns - self._knocked > 50_000_000:
            self._knocked = now_ns
            self.client.enter_motor_mode()  # keep knocking: the driver may be back but not yet answering


class MasterNode(Node):
    role = "master"
    rx_suffix = "link/s2m/rx"
    tx_suffix = "link/m2s/tx"
    rx_type = SlaveSample

    def build_site(self):
        self.truth = GroundTruth()
        return assembly.master_site(self.scen)

    def extra_subscriptions(self, zn: ZenohNode) -> None:
        # the relay's live events cost 2000 callbacks/s (and the relay needs --live-events): only
        # when the controller uses them (the analysis computes the oracle delay from the
        # recorded relay events in any case)
        if self.scen.spec.master.estimator.use == "oracle" or self.opts.oracle:
            zn.subscribe("relay/events", self.truth.on_event)

    def make_step(self, client: Any, tx: Any, obs: Any):
        site = self.site
        truth = self.truth
        put_tx, observe, flush = tx.put, obs.message, obs.flush
        watch = self.watch

        poll = client.poll

        def step(now_ns: int) -> None:
            poll()
            reply = client.latest_reply
            watch.check(now_ns, reply)
            x_m, v_m = (reply.position, reply.velocity) if reply is not None else (0.0, 0.0)
            reading = client.latest_force
            f_h = reading.force if reading is not None else 0.0
            latest = site.receiver.latest
            oracle = truth.round_trip(latest[0].seq, latest[0].echo_seq) if latest is not None else None
            out = site.step(now_ns, x_m, v_m, f_h, oracle)
            client.command_torque(out.u_m)
            if not watch.lost:  # a silent driver means stale sensors: let the slave see the link go stale
                put_tx(encode(out.tx))
            observe("master/telemetry", now_ns, encode(out.telemetry))
            flush(now_ns)  # in this wake-up, right after the control sample (when a batch is due)

        return step


class SlaveNode(Node):
    role = "slave"
    rx_suffix = "link/m2s/rx"
    tx_suffix = "link/s2m/tx"
    rx_type = MasterSample

    def build_site(self):
        return assembly.slave_site(self.scen)

    def make_step(self, client: Any, tx: Any, obs: Any):
        site = self.site
        put_tx, observe, flush = tx.put, obs.message, obs.flush
        watch = self.watch

        poll = client.poll

        def step(now_ns: int) -> None:
            poll()
            reply = client.latest_reply
            watch.check(now_ns, reply)
            x_s, v_s = (reply.position, reply.velocity) if reply is not None else (0.0, 0.0)
            reading = client.latest_force
            f_e = reading.force if reading is not None else 0.0
            out = site.step(now_ns, x_s, v_s, f_e)
            client.command_torque(out.u_s)
            if not watch.lost:  # stale F_e: the master must see the link go stale and fade F_r
                put_tx(encode(out.tx))
            observe("slave/telemetry", now_ns, encode(out.telemetry))
            flush(now_ns)

        return step


def build_parser(role: str):
    import argparse

    from hil.cli.common import add_scenario_options, parser
    from hil.transport import add_zenoh_arguments

    p = parser(role, f"Run the {role} node: the {role} site's controller in a fixed-rate loop between its CAN "
                     "device and the Zenoh link to the other site.")
    p.add_argument("--scenario", required=True, help="scenario YAML file")
    add_scenario_options(p, positional=False)
    p.add_argument("--can", required=True, metavar="INTERFACE:CHANNEL",
                   help="the site's CAN bus, e.g. socketcan:vcan0, udp_multicast:239.74.0.1, virtual:master")
    p.add_argument("--params", type=Path, help="device file (default: the scenario's device for this arm)")
    p.add_argument("--rate", type=float, help="loop rate in Hz (default: the scenario's)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: run until SIGINT/SIGTERM)")
    p.add_argument("--no-rt", dest="realtime", action="store_false", help="do not try SCHED_FIFO")
    p.add_argument("--cpu", type=int, help="pin the process to this CPU")
    if role == "master":
        p.add_argument("--oracle", action="store_true",
                       help="subscribe to the relay's live events (hil relay --live-events) for the oracle "
                            "estimate even when the controller uses another estimator (costs 2000 callbacks/s)")
    add_zenoh_arguments(p)
    assert isinstance(p, argparse.ArgumentParser)
    return p


def node_main(role: str, argv: list[str] | None) -> int:
    from hil.cli.common import cli_entry
    from hil.errors import ConfigError
    from hil.scenario import load_scenario
    from hil.transport import zenoh_options

    def body(args) -> int:
        from hil.can.bus import parse_can_spec

        if args.rate is not None and not (10 <= args.rate <= 20000):
            raise ConfigError(f"expected a rate between 10 and 20000 Hz, found {args.rate:g}", field="--rate")
        can = str(parse_can_spec(args.can))  # before any session, bus or real-time setting
        scen = load_scenario(args.scenario, args.overrides)
        opts = NodeOptions(can=can, zenoh=zenoh_options(args), params=args.params, rate=args.rate,
                           duration=args.duration, realtime=args.realtime, cpu=args.cpu,
                           oracle=getattr(args, "oracle", False))
        node = MasterNode(scen, opts) if role == "master" else SlaveNode(scen, opts)
        return node.run(StopFlag().install())

    return cli_entry(body, lambda: build_parser(role))(argv)
