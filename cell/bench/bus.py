"""`cell bench bus`: Zenoh latency, recorder throughput and the recorder's overhead on a build.

1. latency: ArmState at 100 Hz from one session to another over loopback TCP (same process),
   p50/p99 of receive time - send time over >= 1000 messages;
2. recorder throughput: ArmStates written as fast as possible for a few seconds (messages/s,
   MB/s of JSON in, MB/s of file out), directly and delivered over the bus;
3. recorder overhead on a twin build (goal <= 5 %): an A/B of a build loop - the full twin
   stepped 10 ms of simulated time per tick, an ArmState published per tick, status and
   instructions now and then - without and with a Recorder subscribed on the same session,
   interleaved repeats (minimum), CPU time of the whole process. `recorder_overhead(build=...)` takes
   any build(bus, ticks) callable;
4. recorder overhead on a real twin build (`--build-pairs`, 0 to skip): the scripted seed-3
   build (perception off, motion planning, twin execution) with and without recording. Its
   CPU varies run to run by ±15 % by itself (time-bounded planning), so the A/B is printed
   but the verdict is the accounted cost: the recorder's own thread CPU plus the bus's cost of
   delivering to one more subscriber (fixed-work A/B), over the build's CPU.
"""
from __future__ import annotations

import json
import os
import tempfile
import threading
import time

import numpy as np

from cell.core.messages import ArmState, Instruction, Status
from cell.runtime.bus import Bus
from cell.runtime.recorder import Recorder, recorder_cpu_probe

GOAL_OVERHEAD_PCT = 5.0


def add_args(p):
    p.add_argument("--messages", type=int, default=1000, help="latency samples at 100 Hz (>= 1000)")
    p.add_argument("--rate", type=float, default=100.0, help="arm-state rate, Hz")
    p.add_argument("--seconds", type=float, default=3.0, help="recorder throughput duration")
    p.add_argument("--ticks", type=int, default=1500, help="build-loop ticks per A/B run")
    p.add_argument("--repeats", type=int, default=5, help="A/B pairs (interleaved)")
    p.add_argument("--build-pairs", type=int, default=2, help="real twin builds with/without the recorder (0: skip)")
    p.add_argument("--json", action="store_true", help="last line: one JSON object")


def _q(i):
    return [0.001 * i + 0.1 * j for j in range(7)]


def latency(n: int = 1000, rate: float = 100.0) -> dict:
    a, b = Bus.pair()
    try:
        lat, done = [], threading.Event()

        def on_state(msg, key):
            lat.append(time.time() - msg.t)
            if len(lat) >= n:
                done.set()
        b.subscribe("arm/state", on_state)
        a.wait_matching("arm/state")
        period, t_next = 1.0 / rate, time.perf_counter()
        for i in range(n):
            a.publish("arm/state", ArmState(t=time.time(), q=_q(i), qd=[0.0] * 7))
            t_next += period
            time.sleep(max(0.0, t_next - time.perf_counter()))
        done.wait(5)
    finally:
        b.close()
        a.close()
    ms = np.asarray(lat) * 1e3
    return {"sent": n, "received": len(lat), "rate_hz": rate, "p50_ms": round(float(np.percentile(ms, 50)), 3),
            "p99_ms": round(float(np.percentile(ms, 99)), 3), "max_ms": round(float(ms.max()), 3)}


def throughput(seconds: float = 3.0) -> dict:
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "direct.mcap")
        rec = Recorder(path=path)
        k, n, t0 = "cell/cell0/arm/state", 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(100):
                data = ArmState(t=time.time(), q=_q(n), qd=[0.0] * 7).encode()
                rec._on_sample(data, k)          # the path a bus sample takes: decode + write
                n += 1
        wall = time.perf_counter() - t0
        rec.close()
        direct = {"messages": n, "msgs_per_s": round(n / wall), "json_mb_per_s": round(rec.bytes / wall / 1e6, 2),
                  "file_mb_per_s": round(os.path.getsize(path) / wall / 1e6, 2),
                  "bytes_per_msg": round(rec.bytes / n, 1)}
        a, b = Bus.pair()
        try:
            rec = Recorder(b, os.path.join(d, "bus.mcap")).start()
            a.wait_matching("arm/state")
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds / 2:
                for _ in range(50):
                    a.publish("arm/state", ArmState(t=time.time(), q=_q(n), qd=[0.0] * 7))
                    n += 1
            sent_wall = time.perf_counter() - t0
            deadline = time.monotonic() + 5
            while rec.count < n and time.monotonic() < deadline:
                time.sleep(0.01)
            wall = time.perf_counter() - t0
            rec.close()
        finally:
            b.close()
            a.close()
        over_bus = {"sent": n, "sent_per_s": round(n / sent_wall), "recorded": rec.count,
                    "recorded_per_s": round(rec.count / wall)}
    return {"direct": direct, "over_bus": over_bus}


# -- overhead on a build ------------------------------------------------------------------------------
def simulated_build(bus: Bus, ticks: int):
    """A twin build loop without planning: the full twin (table, xArm7, cliffs, blocks) stepped
    10 ms of simulated time per tick, an ArmState per tick, a status and an instruction every
    100 ticks (one design step)."""
    from cell.core.tasks import task_from_seed
    from cell.sim_twin.world import HOME_JOINTS, REFERENCE, World
    world = World(task_from_seed(0), REFERENCE, full=True)
    sub = max(1, round(0.01 / world.profile.dt))
    q0 = np.asarray(HOME_JOINTS)
    try:
        for i in range(ticks):
            q = q0 + 0.2 * np.sin(i * 0.01 + np.arange(7))
            world.set_arm(q)
            world.step(sub)
            bus.publish("arm/state", ArmState(t=time.time(), q=q.tolist(), qd=[0.0] * 7))
            if i % 100 == 0:
                bus.publish("status", Status(stage="execute", step=i // 100, elapsed=i * 0.01))
                bus.publish("instruction", Instruction(block_id=1, index=1, y=0.6, z=0.27, theta=0.0,
                                                       step=i // 100))
    finally:
        world.close()


def recorder_overhead(build=simulated_build, ticks: int = 1500, repeats: int = 5, where: str = "thread",
                      bar=None) -> dict:
    """A/B of build(bus, ticks) without and with a Recorder (interleaved, minimum of the repeats).
    where="thread": the recorder subscribes on the build's own session (all components in one
    process, the default); "process": `python -m cell.runtime.recorder` in another process, connected
    over loopback TCP. The CPU time is the build process's. Returns overheads in % and the
    per-message cost. `bar` (a Progress) counts the 2 x repeats measured runs."""
    runs = {"without": [], "with": []}
    with tempfile.TemporaryDirectory() as d:
        bus = Bus.open(listen=["tcp/127.0.0.1:0"], adminspace=True) if where == "process" else Bus.open()
        try:
            build(bus, 50)                                   # warm up imports and the twin
            for r in range(repeats):
                for mode in ("without", "with") if r % 2 == 0 else ("with", "without"):
                    rec = _start_recorder(bus, os.path.join(d, f"{mode}{r}.mcap"), where) if mode == "with" else None
                    c0, w0 = time.process_time(), time.perf_counter()
                    build(bus, ticks)
                    runs[mode].append((time.process_time() - c0, time.perf_counter() - w0))
                    if rec is not None:
                        rec.stop(ticks)
                    if bar is not None:
                        bar.update(extra=where)
        finally:
            bus.close()
    # the minimum over repeats: other load on the machine only ever adds time
    cpu = {m: float(min(c for c, _ in v)) for m, v in runs.items()}
    wall = {m: float(min(w for _, w in v)) for m, v in runs.items()}
    msgs = ticks * 1.02                                      # arm states + status/instructions
    return {"where": where, "ticks": ticks, "repeats": repeats,
            "cpu_s": {m: round(v, 3) for m, v in cpu.items()}, "wall_s": {m: round(v, 3) for m, v in wall.items()},
            "cpu_overhead_pct": round(100 * (cpu["with"] - cpu["without"]) / cpu["without"], 2),
            "wall_overhead_pct": round(100 * (wall["with"] - wall["without"]) / wall["without"], 2),
            "us_per_msg": round(1e6 * (cpu["with"] - cpu["without"]) / msgs, 1),
            "build_us_per_tick": round(1e6 * cpu["without"] / ticks, 1), "goal_pct": GOAL_OVERHEAD_PCT}


class _InThread:
    def __init__(self, bus, path):
        self.rec = Recorder(bus, path).start()

    def stop(self, expect):
        end = time.monotonic() + 5
        while self.rec.count < expect and time.monotonic() < end:
            time.sleep(0.001)
        self.rec.close()


class _InProcess:
    def __init__(self, bus, path):
        import subprocess
        import sys
        self.p = subprocess.Popen([sys.executable, "-m", "cell.runtime.recorder", "--connect", bus.locators()[0],
                                   "--out", path], stdout=subprocess.PIPE, text=True)
        line = self.p.stdout.readline()
        if not line.startswith("recording"):
            raise RuntimeError(f"the recorder process did not start: {line!r}")
        bus.wait_matching("arm/state", 10)
        bus.wait_matching("status", 10)

    def stop(self, expect):
        import signal
        time.sleep(0.2)
        self.p.send_signal(signal.SIGTERM)
        out, _ = self.p.communicate(timeout=20)
        self.count = int(out.split()[1]) if out.startswith("recorded") else -1


def _start_recorder(bus, path, where):
    return _InProcess(bus, path) if where == "process" else _InThread(bus, path)


# -- overhead on a real twin build ---------------------------------------------------------------------
def _real_build(record: bool, out: str):
    from cell.core.errors import Fault
    from cell.core.paths import DEFAULT_TELEPORT_POLICY
    from cell.core.tasks import HEADLINE, TaskConfig, task_from_seed
    from cell.runtime.build import BuildOptions, run_build
    scene = task_from_seed(3, TaskConfig(n_choices=(7,), gap_range=HEADLINE["gap_range"]))
    c0, w0 = time.process_time(), time.perf_counter()
    r = run_build(scene, BuildOptions(str(DEFAULT_TELEPORT_POLICY), designer="scripted", display=None, record=record,
                                      out=out, scan="ground_truth", seed=3))
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    if not r.verified:
        raise Fault("bench bus: the seed-3 build did not verify; the comparison needs the same build both ways")
    return cpu, wall, r.recorder_cpu_s or 0.0, r.recorded_messages


def delivery_cost(n: int = 20000, rounds: int = 5) -> float:
    """CPU seconds per message that one extra `**` subscriber (doing nothing) adds to a session
    publishing arm states: interleaved A/B on a fixed loop, median of the differences."""
    import statistics
    bus = Bus.open()
    msgs = [ArmState(t=0.0, q=_q(i), qd=[0.0] * 7) for i in range(n)]
    diffs = []
    try:
        def loop():
            c0 = time.process_time()
            for m in msgs:
                bus.publish("arm/state", m)
            time.sleep(0.2)                       # let the last deliveries land
            return time.process_time() - c0
        for _ in range(rounds):
            bare = loop()
            sub = bus.subscribe("**", lambda data, k: None, raw=True)
            with_sub = loop()
            sub.undeclare()
            diffs.append((with_sub - bare) / n)
    finally:
        bus.close()
    return max(0.0, statistics.median(diffs))


def build_overhead(pairs: int = 2, log=None, bar=None) -> dict:
    """The recorder on real seed-3 twin builds: A/B per interleaved pair, and the accounted cost.
    `bar` (a Progress) counts the 1 + 2 x pairs builds, the warm-up first."""
    import statistics
    pr = []
    with tempfile.TemporaryDirectory() as d:
        _real_build(True, f"{d}/warm-up.mcap")         # imports, caches, first worlds: not measured
        if bar is not None:
            bar.update()
        for k in range(pairs):
            order = (False, True) if k % 2 == 0 else (True, False)
            got = {}
            for rec in order:
                got[rec] = _real_build(rec, f"{d}/r{k}.mcap")
                if bar is not None:
                    bar.update()
            pr.append(got)
            if log:
                a, b = got[False], got[True]
                log(f"  pair {k + 1}: build CPU {a[0]:.2f} -> {b[0]:.2f} s ({100 * (b[0] / a[0] - 1):+.1f} %), "
                    f"recorder's own CPU {b[2]:.3f} s over {b[3]} messages")
    per_msg = delivery_cost()
    ab = [p[True][0] / p[False][0] - 1 for p in pr]
    acc = [(p[True][2] + per_msg * p[True][3]) / p[False][0] for p in pr]
    return {"pairs": pairs,
            "cpu_s": {"without": [round(p[False][0], 3) for p in pr], "with": [round(p[True][0], 3) for p in pr]},
            "wall_s": {"without": [round(p[False][1], 3) for p in pr], "with": [round(p[True][1], 3) for p in pr]},
            "ab_cpu_overhead_pct": [round(100 * x, 2) for x in ab],
            "recorder_cpu_s": [round(p[True][2], 4) for p in pr], "messages": [p[True][3] for p in pr],
            "delivery_us_per_message": round(per_msg * 1e6, 2),
            "accounted_overhead_pct": round(100 * statistics.median(acc), 3),
            "goal_pct": GOAL_OVERHEAD_PCT}


def run(args) -> int:
    from cell.core.errors import UsageError
    if args.messages < 1000:
        raise UsageError(f"--messages: at least 1000 for a p99, got {args.messages}")
    if not (args.rate > 0 and args.seconds > 0 and args.ticks > 0 and args.repeats > 0):
        raise UsageError("--rate, --seconds, --ticks and --repeats must be positive")
    if args.build_pairs < 0:
        raise UsageError(f"--build-pairs: 0 or more, got {args.build_pairs}")
    print(f"latency: {args.messages} arm states at {args.rate:g} Hz, two sessions over loopback TCP ...", flush=True)
    lat = latency(args.messages, args.rate)
    print(f"  p50 {lat['p50_ms']:.3f} ms  p99 {lat['p99_ms']:.3f} ms  max {lat['max_ms']:.3f} ms  "
          f"({lat['received']}/{lat['sent']} received)")
    print(f"recorder throughput: {args.seconds:g} s of arm states as fast as possible ...", flush=True)
    thr = throughput(args.seconds)
    dr, ob = thr["direct"], thr["over_bus"]
    print(f"  direct   {dr['msgs_per_s']:>7} msg/s  {dr['json_mb_per_s']:.2f} MB/s JSON in  "
          f"{dr['file_mb_per_s']:.2f} MB/s file out ({dr['bytes_per_msg']:.0f} B/msg)")
    print(f"  over bus {ob['recorded_per_s']:>7} msg/s recorded ({ob['recorded']}/{ob['sent']})")
    print(f"recorder overhead on a simulated twin build: {args.repeats} x A/B of {args.ticks} ticks ...", flush=True)
    from cell.core.progress import Progress
    wheres = ("thread", "process")
    with Progress("bench bus", len(wheres) * 2 * args.repeats, "runs") as bar:
        ov = {w: recorder_overhead(ticks=args.ticks, repeats=args.repeats, where=w, bar=bar) for w in wheres}
    per_msg = recorder_cpu_probe()
    for w, o in ov.items():
        print(f"  recorder in {'the same process' if w == 'thread' else 'its own process'}: build CPU "
              f"{o['cpu_s']['without']:.3f} -> {o['cpu_s']['with']:.3f} s ({o['cpu_overhead_pct']:+.2f} %), wall "
              f"{o['wall_s']['without']:.3f} -> {o['wall_s']['with']:.3f} s ({o['wall_overhead_pct']:+.2f} %), "
              f"{o['us_per_msg']:.1f} us/msg on a {o['build_us_per_tick']:.0f} us tick")
    t = ov["thread"]
    ov["recorder_cpu_us_per_msg"] = round(per_msg * 1e6, 1)
    ov["realtime_100hz_pct_of_one_core"] = round(100 * 100 * max(t["us_per_msg"], 0) * 1e-6, 2)
    print(f"  recorder alone {ov['recorder_cpu_us_per_msg']:.1f} us CPU per message (decode + MCAP write); "
          f"a real-time 100 Hz build: {ov['realtime_100hz_pct_of_one_core']:.2f} % of a core (goal <= {GOAL_OVERHEAD_PCT:g} %)")
    out = {"latency": lat, "recorder_throughput": thr, "recorder_overhead": ov}
    if args.build_pairs > 0:
        print(f"recorder overhead on real twin builds (scripted, seed 3): warm-up + {args.build_pairs} "
              f"interleaved pairs ...", flush=True)
        with Progress("bench bus", 1 + 2 * args.build_pairs, "builds") as bar:
            bo = build_overhead(args.build_pairs, log=lambda m: print(m, flush=True), bar=bar)
        print(f"  accounted: {bo['accounted_overhead_pct']:.2f} % of the build's CPU (recorder "
              f"{', '.join(f'{x:.3f}' for x in bo['recorder_cpu_s'])} s + delivery {bo['delivery_us_per_message']:.1f} "
              f"us/msg; goal <= {GOAL_OVERHEAD_PCT:g} %); A/B {', '.join(f'{x:+.1f}' for x in bo['ab_cpu_overhead_pct'])} %"
              f" (the build's own CPU varies by more than the goal)")
        out["recorder_overhead_build"] = bo
    if args.json:
        print(json.dumps(out))
    return 0
