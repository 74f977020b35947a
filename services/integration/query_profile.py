"""Where a pick's overhead goes inside its queries: every query of a ``harvest demo`` timed from
the orchestrator's send to the peer's handler and back, with the handlers' parts.

Instrumentation for measurement only, installed in every process of the cell (the children
inherit ``PYTHONPATH`` with a ``sitecustomize`` that calls :func:`install` when
``HARVEST_QUERY_PROFILE`` names a folder): the bus's query and queryable paths and the motion,
gripper and driver calls named in :data:`SPANS` are wrapped to append one JSON line per event to
``<folder>/<pid>.jsonl`` (wall-clock ns, ``time.time_ns``: one clock for every process on the
machine and the run records). Nothing in the services changes; without the variable nothing is
installed. :func:`analyse` joins the events with the run records into per-step medians.

Run: ``python -m services.integration.query_profile [--demos 1] [--crop marigold] [--keep DIR]`` (prints the table;
``--analyse DIR`` reads a kept run again); ``bench/orchestrator.py`` writes it into its result file.
"""

from __future__ import annotations

import argparse
import importlib
import io
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

ENV = "HARVEST_QUERY_PROFILE"
_tl = threading.local()
_out = None
_out_lock = threading.Lock()

#: (module, class or "" for a module function, attribute, label): the calls timed as spans,
#: attributed to the query being answered on the thread that makes them (or free-standing).
SPANS = [
    ("services.motion.handlers", "MotionHandlers", "_execute_refusal", "execute: checks + start read"),
    ("services.motion.handlers", "MotionHandlers", "_run", "execute: run"),
    ("services.motion.handlers", "", "execute_path", "execute: execute_path (reported motion)"),
    ("services.motion.handlers", "MotionHandlers", "_plan_start", "plan: start read"),
    ("services.motion.commands", "", "plan_for", "plan: planner"),
    ("services.motion.joint_states", "JointStates", "read_fresh", "joints: read_fresh"),
    ("services.motion.joint_states", "JointStates", "publish", "joints: publish"),
    ("services.motion.drivers", "MyCobotDriver", "_exchange", "driver: exchange"),
    ("services.motion.drivers", "MyCobotDriver", "_write", "driver: write (incl. pacing)"),
    ("services.motion.drivers", "MyCobotDriver", "move_to", "driver: move_to"),
    ("services.gripper.handlers", "GripperHandlers", "handle", "gripper: handle"),
    ("services.gripper.driver", "SerialGripperDriver", "inflate", "gripper: inflate (reported)"),
    ("services.gripper.driver", "SerialGripperDriver", "release", "gripper: release (reported)"),
    ("services.gripper.driver", "SerialGripperDriver", "cut", "gripper: cut (reported)"),
    ("services.gripper.service", "GripperService", "_publish_state", "gripper: publish state"),
    ("services.orchestrator.recorder", "Recorder", "event", "orch: record + event"),
    ("services.orchestrator.recorder", "Recorder", "score", "orch: score record"),
    ("services.orchestrator.recorder", "Recorder", "set_step", "orch: set_step record"),
    ("services.orchestrator.calls", "GuardedCalls", "call", "orch: guarded call"),
]


def _emit(**ev) -> None:
    line = json.dumps(ev, default=str) + "\n"
    with _out_lock:
        _out.write(line)
        _out.flush()


def _ctx():
    return getattr(_tl, "ctx", None)


def _timed(fn, label: str):
    def wrapper(*a, **kw):
        t0 = time.time_ns()
        try:
            return fn(*a, **kw)
        finally:
            t1 = time.time_ns()
            extra = a[1][3] if label == "driver: exchange" and len(a) > 1 else None  # the command byte
            span = [label, t0, t1, extra, threading.current_thread().name]
            ctx = _ctx()
            if ctx is not None:
                ctx.setdefault("spans", []).append(span)
            else:
                _emit(kind="span", pid=os.getpid(), span=span)
    wrapper.__wrapped__ = fn
    return wrapper


def _stamped(fn, key: str, elsewhere=None):
    """``fn`` timed into the current query's ``key`` list; ``elsewhere(args, t0)`` when no query is
    being sent or answered on this thread."""
    def wrapper(*a, **kw):
        t0 = time.time_ns()
        try:
            return fn(*a, **kw)
        finally:
            ctx = _ctx()
            if ctx is not None:
                ctx.setdefault(key, []).append((t0, time.time_ns()))
            elif elsewhere is not None:
                elsewhere(a, t0)
    return wrapper


def _reported(result) -> dict:
    """What a reply reports as the peer's own time (s)."""
    out = {"type": type(result).__name__}
    for name in ("duration_s", "planning_ms"):
        v = getattr(result, name, None)
        if isinstance(v, (int, float)):
            out[name] = float(v)
    targets = getattr(result, "targets", None)
    if isinstance(targets, list):  # what a frame offered the selection (crop, confidence)
        out["targets"] = [(t.crop, round(float(t.confidence), 3)) for t in targets]
        out["frame"] = [result.header.frame_id, result.header.stamp_ns]
    timings = getattr(result, "timings_ms", None)
    if isinstance(timings, dict):  # vision's capture and detection, as the re-centre step counts it
        out["perception_ms"] = float(timings.get("grab", 0.0)) + float(timings.get("total", 0.0))
    return out


def install(folder: str) -> None:
    """Wrap the bus and the calls of :data:`SPANS`; events go to ``folder/<pid>.jsonl``."""
    global _out
    import services.common.bus as B

    Path(folder).mkdir(parents=True, exist_ok=True)
    _out = open(Path(folder) / f"{os.getpid()}.jsonl", "a", encoding="utf-8")
    enc, dec = B.encode, B.decode

    def free_decode(args, t0: int) -> None:  # a subscription's message: what the process listens to
        schema = args[1].__name__ if len(args) > 1 else "?"
        _emit(kind="span", pid=os.getpid(), span=["decode " + schema, t0, time.time_ns(), None,
                                                  threading.current_thread().name])

    encode, decode = _stamped(enc, "enc"), _stamped(dec, "dec", free_decode)
    B.encode, B.decode = encode, decode

    class SnTap:
        def __init__(self, inner):
            self.inner = inner

        def __iter__(self):
            return self

        def __next__(self):
            v = next(self.inner)
            ctx = _ctx()
            if ctx is not None:
                ctx["sn"] = v
            return v

    orig_query = B.Bus.query

    def query(self, key, request, reply, timeout=2.0):
        if not isinstance(self._source_sn, SnTap):
            self._source_sn = SnTap(self._source_sn)
        outer, _tl.ctx = _ctx(), {}
        t0 = time.time_ns()
        result = None
        try:
            result = orig_query(self, key, request, reply, timeout)
            return result
        finally:
            ctx, _tl.ctx = _tl.ctx, outer
            _emit(kind="q", pid=os.getpid(), svc=self.service, zid=self.session_id, key=key, t0=t0,
                  t1=time.time_ns(), **ctx, rep=_reported(result) if result is not None else {})

    B.Bus.query = query

    orig_on_query, orig_answer, orig_init = B.Server._on_query, B.Server._answer, B.Server.__init__
    arrived: dict[int, int] = {}

    def on_query(self, q):
        arrived[id(q)] = time.time_ns()
        return orig_on_query(self, q)

    def answer(self, q):
        t_arr = arrived.pop(id(q), None)
        info = q.source_info  # read before the answer drops the query
        sn = info.source_sn if info is not None else None
        src = B.query_source(q)
        outer, _tl.ctx = _ctx(), {}
        t0 = time.time_ns()
        try:
            return orig_answer(self, q)
        finally:
            ctx, _tl.ctx = _tl.ctx, outer
            _emit(kind="s", pid=os.getpid(), svc=self.bus.service, key=self.key, src=src, sn=sn,
                  t_arr=t_arr, t0=t0, t1=time.time_ns(), **ctx)

    def init(self, bus, key, request, handler, *a, **kw):
        orig_init(self, bus, key, request, _stamped(handler, "h"), *a, **kw)

    B.Server._on_query, B.Server._answer, B.Server.__init__ = on_query, answer, init

    for mod_name, cls_name, attr, label in SPANS:
        try:
            mod = importlib.import_module(mod_name)
        except ImportError:
            continue
        owner = getattr(mod, cls_name) if cls_name else mod
        setattr(owner, attr, _timed(getattr(owner, attr), label))


#: The tree this package sits in: on the children's PYTHONPATH, so a checkout's cell imports it.
ROOT = Path(__file__).resolve().parents[2]
SITECUSTOMIZE = f"""import os
if os.environ.get({ENV!r}):
    from services.integration.query_profile import install
    install(os.environ[{ENV!r}])
"""


# -- analysis ---------------------------------------------------------------------------------------
def _ms(a: int, b: int) -> float:
    return (b - a) / 1e6


def load_events(folder: Path) -> list[dict]:
    out = []
    for f in sorted(folder.glob("*.jsonl")):
        for line in f.read_text().splitlines():
            if line.strip():
                out.append(json.loads(line))
    return out


def _reported_ms(rep: dict) -> float:
    """What the peer's reply reports as its own work (ms), as the overhead figures count it."""
    kind = rep.get("type")
    if kind in ("ExecuteResult", "GripperResult"):
        return 1000.0 * rep.get("duration_s", 0.0)
    if kind == "PlanResult":
        return rep.get("planning_ms", 0.0)
    if kind == "DetectionSet":
        return rep.get("perception_ms", 0.0)
    return 0.0


#: The parts of a query's wall time (ms), in the order they happen.
TRANSPORT = ["client encode", "to peer", "peer queue", "peer decode", "peer encode", "peer reply send",
             "back to orchestrator", "client decode"]
#: Spans inside a handler, beyond the peer's reported time, named in the table.
HANDLER_SPANS = {"plan: start read": "plan start read", "execute: checks + start read": "execute start check"}


def query_rows(events: list[dict]) -> list[dict]:
    """The orchestrator's queries, each joined to the peer's answer (by session and query
    sequence number): the parts (ms) of its wall time."""
    servers = {}
    for e in events:
        if e["kind"] == "s":
            servers.setdefault((e["key"], e["src"], e["sn"]), e)
    rows = []
    for q in (e for e in events if e["kind"] == "q" and e["svc"] == "orchestrator"):
        s = servers.get((q["key"], q["zid"], q.get("sn")))
        enc, dec = q.get("enc", []), q.get("dec", [])
        row = {"key": q["key"].split("/", 2)[-1], "t0": q["t0"], "t1": q["t1"], "wall": _ms(q["t0"], q["t1"]),
               "reported": _reported_ms(q.get("rep", {})), "client encode": sum(_ms(a, b) for a, b in enc),
               "client decode": sum(_ms(a, b) for a, b in dec), "matched": s is not None and bool(enc and dec)}
        if row["matched"]:
            senc = s.get("enc", [])
            arrived = s["t_arr"] or s["t0"]
            row["to peer"] = _ms(enc[-1][1], arrived)
            row["peer queue"] = _ms(arrived, s["t0"])
            # The request's decode is the first, the reply's encode the last: those between are
            # the handler's own (e.g. the joint states it publishes), inside its time.
            row["peer decode"] = _ms(*s["dec"][0]) if s.get("dec") else 0.0
            h = s.get("h") or [(0, 0)]
            row["handler"] = _ms(*(h[-1] if isinstance(h[0], (list, tuple)) else h))  # the handler's own span
            row["peer encode"] = _ms(*senc[-1]) if senc else 0.0
            row["peer reply send"] = _ms(senc[-1][1], s["t1"]) if senc else 0.0
            row["back to orchestrator"] = _ms(s["t1"], dec[0][0])
            row["spans"] = s.get("spans", [])
        rows.append(row)
    return rows


def query_parts(row: dict) -> dict[str, float]:
    """One query's wall time (ms) split: transport, the handler's named spans, the rest of the
    handler beyond the reported time, and the reported time (the peer's work)."""
    out = {"reported": row["reported"]}
    if not row["matched"]:
        out["unmatched"] = row["wall"] - row["reported"]
        return out
    out["transport"] = sum(row.get(p, 0.0) for p in TRANSPORT)
    named = 0.0
    for label, t0, t1, _extra, _thread in row["spans"]:
        if label in HANDLER_SPANS:
            out[HANDLER_SPANS[label]] = out.get(HANDLER_SPANS[label], 0.0) + _ms(t0, t1)
            named += _ms(t0, t1)
    # Where a plan's ``planning_ms`` was timed from the request (before this change) its start read
    # is inside the reported time: the read column still shows it, the rest leaves it out.
    read = out.get("plan start read", 0.0)
    inside = read if read and row["handler"] - row["reported"] < read / 2 else 0.0
    out["handler, rest"] = row["handler"] - row["reported"] - (named - inside)
    return out


def step_of(store, run_id: str) -> list[tuple[str, str, int, int]]:
    """(target, step, start ns, end ns) of every step of a run's picked targets."""
    out = []
    picked = {t.target_id for t in store.targets(run_id) if t.outcome == "picked"}
    for s in store.steps(run_id):
        if s["target_id"] in picked:
            start = int(s["started_ns"])
            out.append((s["target_id"], s["step"], start, start + int(1e9 * float(s["duration_s"] or 0.0))))
    return out


#: Checks left running beside the next step (the detach's camera check) query the pose service:
#: off the critical path, not counted in that step's queries.
CHECK_KEY = "/targets/query"
COLUMNS = ["overhead", "orchestrator own", "transport", "plan start read", "execute start check", "handler, rest",
           "unmatched", "queries"]


def analyse(folder: Path, data_dir: Path) -> dict:
    """Per step, medians over the picked targets (ms): the overhead (wall minus the peers' reported
    time), the orchestrator's own part (wall minus its queries), and its queries' parts."""
    from services.orchestrator.records import RunStore

    rows = query_rows(load_events(folder))
    store = RunStore(str(data_dir))
    try:
        steps = [s for r in store.runs(kind="run") for s in step_of(store, r.run_id)]
    finally:
        store.close()
    by_step: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    per_pick: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for target, step, a, b in steps:
        acc = defaultdict(float)
        for r in rows:
            if not (a <= r["t0"] and r["t1"] <= b + 1_000_000):
                continue
            if step != "select" and CHECK_KEY in r["key"]:
                continue
            acc["queries"] += 1
            acc["queries wall"] += r["wall"]
            for k, v in query_parts(r).items():
                acc[k] += v
        acc["wall"] = _ms(a, b)
        acc["orchestrator own"] = acc["wall"] - acc["queries wall"]
        acc["overhead"] = acc["wall"] - acc["reported"]
        for k in COLUMNS + ["wall", "reported"]:
            by_step[step][k].append(acc.get(k, 0.0))
            per_pick[target][k] += acc.get(k, 0.0)
    picks = {k: [p[k] for p in per_pick.values()] for k in COLUMNS + ["wall", "reported"]}
    return {"picks": len(per_pick),
            "steps": {s: {k: statistics.median(v) for k, v in d.items()} for s, d in by_step.items()},
            "pick": {k: statistics.median(v) for k, v in picks.items()} if per_pick else {}}


#: What the table of :func:`markdown` shows (``demos``, ``picks``: how many were profiled).
LEGEND = (
    "`services/integration/query_profile.py`: {demos} more `harvest demo` run(s) ({picks} picks) with every process "
    "instrumented (timestamps only, a line per event appended to a file per process; the instrumentation "
    "costs a little time of its own): each query of the orchestrator timed from its send to the peer's "
    "handler and back, joined to the peer's side by its session and sequence number. Medians over the picks "
    "(ms; the pick row is the median of the per-pick sums, so the step rows need not add up to it). "
    "*overhead*: the step's wall time minus what the peers report (arm motion, planning, the board's own "
    "time, vision's capture and detection); *orchestrator own*: the step's wall time outside its queries "
    "(sequencing, records, events, each call's hand-over to a query thread, the select's pauses between "
    "target queries); *transport*: the request's encode, the bus to the peer, the peer's queue and decode, "
    "the reply's encode and send, the bus back and its decode; *plan start read*: the motion service reading "
    "the arm for a plan's start (0 where the reading that confirmed the last motion's arrival stands in); "
    "*execute start check*: the execute's checks and its own read of the arm, begun after the request "
    "arrived (the start-position interlock); *handler, rest*: the rest of the peers' handlers beyond what "
    "they report (the joint state published after a motion, the gripper's state). A check left running "
    "beside a step (the detach's camera check) is off the critical path and not counted.")


def markdown(result: dict) -> str:
    """The per-step table of :func:`analyse` (medians over picks; a pick's row is the median of
    its sums, so the step rows need not add up to it)."""
    order = ["select", "approach", "recentre", "ingestion", "inflation", "cut", "detach", "discard", "release"]
    steps = [s for s in order if s in result["steps"]]
    lines = ["| step | " + " | ".join(f"{c} ms" if c != "queries" else c for c in COLUMNS) + " |",
             "|---" * (len(COLUMNS) + 1) + "|"]
    for name, d in [(s, result["steps"][s]) for s in steps] + [("**pick**", result["pick"])]:
        lines.append(f"| {name} | " + " | ".join(f"{d.get(c, 0.0):.1f}" for c in COLUMNS) + " |")
    return "\n".join(lines)


def run(demos: int, keep: Path | None = None, crop: str = "blackberry") -> dict:
    """``harvest demo`` ``demos`` times with the instrumentation in every process; the analysis."""
    from services.integration.demo import run_demo

    with tempfile.TemporaryDirectory() as tmp:
        root = keep or Path(tmp)
        site, events, data = root / "site", root / "events", root / "data"
        site.mkdir(parents=True, exist_ok=True)
        (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
        old = {k: os.environ.get(k) for k in (ENV, "PYTHONPATH")}
        os.environ[ENV] = str(events)
        paths = [str(site), str(ROOT)] + ([old["PYTHONPATH"]] if old["PYTHONPATH"] else [])
        os.environ["PYTHONPATH"] = os.pathsep.join(paths)
        try:
            for _ in range(demos):
                text = io.StringIO()
                if run_demo(crop=crop, max_targets=4, data_dir=data, out=text) != 0:
                    raise RuntimeError("harvest demo failed:\n" + text.getvalue()[-2000:])
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        return analyse(events, data)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--demos", type=int, default=1)
    ap.add_argument("--crop", default="blackberry", help="a berry crop, or a flower (marigold, pansy, snapdragon)")
    ap.add_argument("--keep", type=Path, help="keep the raw events and the run records in this folder")
    ap.add_argument("--analyse", type=Path, help="only analyse a folder kept by --keep")
    ap.add_argument("--json", action="store_true", help="print every per-step median as JSON")
    args = ap.parse_args()
    if args.analyse:
        result = analyse(args.analyse / "events", args.analyse / "data")
    else:
        result = run(args.demos, args.keep, args.crop)
    print(f"{result['picks']} picks")
    print(markdown(result))
    if args.json:
        print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
