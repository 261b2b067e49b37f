"""The console's "Robustness" folder: a Monte Carlo of the step test after each redesign, and
a "Tune" action, both off the loop.

Neither runs in the session process or in this (the viser) process: each has a child process
of its own at the lowest CPU priority (nice 19 in a scheduling group of its own,
:func:`lowest_priority`), so a control period never waits for them. The Monte Carlo child
(:func:`mc_main`) flies the controller just designed on the same N robots every time (so two
designs are compared on the same draws), in chunks, and a newer request replaces the running
one at the next chunk: the latest slider position wins. The tuning child (:func:`tune_main`)
runs ``controllers.tune.tune`` on the typed spec; its result goes into the sliders only on
"Accept tuned weights", and it is paused while a Monte Carlo answers a change (both want both
cores; the answer to the slider just moved comes first). The folder's labels are a contract
like the dashboard's: "Robustness", "Monte Carlo after each redesign", "robots", "histogram",
"Run Monte Carlo", "Tune", "spec (TOML)", "robust robots (0: nominal)", "budget [s]",
"Start tuning", "Cancel tuning", "Accept tuned weights", "Discard".
"""

from __future__ import annotations

if __name__ == "__main__":  # this child's entry point: its set-up before numpy loads
    from app.runtime import setup
    setup()

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from app.numfmt import readable
from controllers.metrics import METRIC_KEYS, metric_title

MC_ROBOTS = 200
MAX_TUNE_PAUSE_S = 10.0
"""A tuning paused for a Monte Carlo resumes after this at the latest [s] (a Monte Carlo child
that does not answer cannot hold it)."""
MC_CHUNK = 25
CLOSE_WAIT_S = 0.5
"""How long a closing console waits for its children to end by themselves [s]: an idle child
ends well within it; one still starting (its imports are slow at the lowest priority) or in the
middle of a chunk reads its stop only later, and is killed: it holds nothing to save."""
MC_SEED = 0
SHOWN = ("peak_accel_deg", "peak_stop_deg", "reject_accel_s", "reject_stop_s")
"""The metrics whose p95 the folder shows."""
DEFAULT_SPEC = "[max]\nrise_s = 0.7\npeak_accel_deg = 0.69\nreject_accel_s = 3.05\n"
HIST_BINS = 20


def lowest_priority() -> None:
    """Run this process at the lowest CPU priority, also against the console's session.

    With the kernel's autogroup scheduling a thread's nice only ranks it within its session's
    group, and groups share the CPU as equals: a child at nice 19 in the console's session still
    takes the session group's share, and on a loaded machine the control loop then misses
    periods. So the child starts a session of its own (``setsid``: a new group) and gives that
    group nice 19 (``/proc/self/autogroup``), besides its own threads (inherited by the numba
    threads it starts later)."""
    try:
        os.setsid()
    except OSError:  # already a session leader
        pass
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write("19")
    except OSError:  # no autogroup scheduling here: the thread nice is what counts
        pass
    try:
        os.nice(19)
    except OSError:  # pragma: no cover - not permitted: run anyway
        pass


# ---------------------------------------------------------------------------- children
def mc_summary(rows: list[dict], total: int, seconds: float, axes) -> dict:
    """What the folder shows of a Monte Carlo's rows (so far)."""
    n = len(rows)
    values = {a: {m: [r[f"{a}.{m}"] for r in rows] for m in METRIC_KEYS} for a in axes}
    p95 = {}
    for a in axes:
        p95[a] = {}
        for m in METRIC_KEYS:
            v = np.array([x for x in values[a][m] if x is not None], dtype=float)
            p95[a][m] = float(np.percentile(v, 95.0)) if v.size else None
    return {"done": n, "total": total, "seconds": seconds,
            "success_rate": (sum(not r["fallen"] for r in rows) / n) if n else None,
            "falls": {a: sum(r[f"{a}.status"] != "ok" for r in rows) for a in axes},
            "p95": p95, "values": values}


def mc_spec(uncertainty):
    """The console's Monte Carlo: the step test of both axes on robots of ``uncertainty``,
    integrated with SSPRK(4,3) at one 10 ms step (module docstring)."""
    from controllers.montecarlo import SweepSpec
    from rada_model.simulator import BATCH_CONFIG
    return SweepSpec(uncertainty, config=BATCH_CONFIG)


def monte_carlo(spec, robots: list, controller, chunk: int = MC_CHUNK, pool=None):
    """The rows of ``robots`` (``controllers.montecarlo.measure``), a chunk of ``chunk`` robots at a
    time as each is done: the next chunk simulates on ``pool``'s thread (one of its own if
    none; the batch kernel releases the GIL) while this one's metrics are computed. Closed
    early, it waits for the chunk still simulating."""
    from controllers.montecarlo import chunks, measure, simulate_robots
    parts = chunks(len(robots), chunk)
    own = pool is None
    if own:
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rada-mc-sim")

    def sim(i):
        return simulate_robots(spec, robots[parts[i].start:parts[i].stop], controller)

    nxt = pool.submit(sim, 0) if parts else None
    try:
        for i in range(len(parts)):
            now = nxt.result()
            nxt = pool.submit(sim, i + 1) if i + 1 < len(parts) else None
            yield measure(spec, now)  # the next chunk simulates meanwhile
    finally:
        if nxt is not None:
            nxt.result()
        if own:
            pool.shutdown()


def mc_main(conn, params, uncertainty_text: str | None = None, chunk: int = MC_CHUNK) -> None:
    """The Monte Carlo child: ``("mc", job, controller, data, robots)`` runs one (the latest
    wins), ``("stop",)`` ends; it answers ``("mc_progress" | "mc_done" | "mc_error", job,
    payload)``.

    Notes
    -----
    It flies N robots of ``static/uncertainty/thesis.toml`` (:data:`MC_ROBOTS` by default)
    through the step test of both axes in chunks of :data:`MC_CHUNK` robots and reports after each
    chunk. It integrates with SSPRK(4,3) at one 10 ms step (``rada_model.simulator.BATCH_CONFIG``,
    as ``rada sweep`` does by default), so that 200 robots answer within the folder's 2 s goal.
    """
    lowest_priority()
    from controllers import registry
    from controllers.uncertainty import Uncertainty
    unc = (Uncertainty.from_text(uncertainty_text, "<console>", params) if uncertainty_text
           else Uncertainty.load(None, params))
    spec = mc_spec(unc)
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rada-mc-sim")
    robots: list = []
    pending = None
    while True:
        try:
            msg = pending if pending is not None else conn.recv()
        except (EOFError, OSError):
            return
        pending = None
        if msg[0] == "stop":
            return
        if msg[0] != "mc":
            continue
        _, job, controller, data, n = msg
        t0 = time.perf_counter()
        try:
            ctrl = registry.build(controller, params, data, role="scenario")
        except ValueError as e:
            conn.send(("mc_error", job, f"design refused: {e}"))
            continue
        while len(robots) < n:
            robots.append(unc.robot(params, MC_SEED, len(robots)))
        rows: list[dict] = []
        parts = monte_carlo(spec, robots[:n], ctrl, chunk, pool)
        try:
            for part in parts:
                rows += part
                done = len(rows) == n
                conn.send(("mc_done" if done else "mc_progress", job,
                           mc_summary(rows, n, time.perf_counter() - t0, spec.axes)))
                if conn.poll():
                    pending = conn.recv()
                    if pending[0] in ("mc", "stop"):
                        break
                    pending = None
        finally:
            parts.close()  # an abandoned chunk finishes before the next job's


def tune_main(conn, params, uncertainty_text: str | None = None) -> None:
    """The tuning child: ``("tune", job, spec_text, budget, robust, start)`` runs one,
    ``("cancel",)`` stops it, ``("stop",)`` ends; it answers ``("tune_progress" | "tune_done" |
    "tune_error", job, payload)``.

    Notes
    -----
    Runs from the sliders' weights, reporting every generation; "Cancel" stops it. While a Monte
    Carlo answers a change it is paused (``SIGSTOP``, resumed when the Monte Carlo is done, or after
    :data:`MAX_TUNE_PAUSE_S` at most); its budget counts the pause.
    """
    lowest_priority()
    import tomllib

    from controllers.tune import TuneSpec, tune
    from controllers.uncertainty import Uncertainty
    pending = None
    while True:
        try:
            msg = pending if pending is not None else conn.recv()
        except (EOFError, OSError):
            return
        pending = None
        if msg[0] == "stop":
            return
        if msg[0] != "tune":
            continue
        _, job, text, budget, robust, start = msg
        try:
            spec = TuneSpec.from_mapping(tomllib.loads(text), "the spec")
            robots = None
            if robust:
                unc = (Uncertainty.from_text(uncertainty_text, "<console>", params)
                       if uncertainty_text else Uncertainty.load(None, params))
                robots = [unc.robot(params, MC_SEED, k) for k in range(int(robust))]
        except (ValueError, tomllib.TOMLDecodeError) as e:
            conn.send(("tune_error", job, f"spec refused: {' '.join(str(e).split())}"))
            continue
        stop = {"now": False, "end": False}

        def should_stop(stop=stop) -> bool:
            nonlocal pending
            while conn.poll():
                m = conn.recv()
                if m[0] in ("cancel", "stop", "tune"):  # a new tuning replaces this one
                    stop["now"] = True
                    stop["end"] = stop["end"] or m[0] == "stop"
                    pending = m if m[0] == "tune" else pending
            return stop["now"]

        def progress(gen, elapsed, best, job=job, budget=budget) -> None:
            conn.send(("tune_progress", job, {
                "generation": gen, "seconds": elapsed, "budget": budget,
                "evaluations": best.evaluations, "score": best.evaluation.score}))

        try:
            r = tune(params, spec, float(budget), 0, robots, start, on_generation=progress,
                     should_stop=should_stop)
        except ValueError as e:
            conn.send(("tune_error", job, str(e)))
            continue
        conn.send(("tune_done", job, {
            "weights": r.weights, "met": r.met, "score": r.evaluation.score,
            "metrics": r.evaluation.metrics, "evaluations": r.evaluations,
            "generations": r.generations, "seconds": r.seconds, "stopped": r.stopped,
            "spec": {"max": spec.max, "min": spec.min}}))
        if stop["end"]:
            return


CHILDREN = {"mc": mc_main, "tune": tune_main}


class JobProcess:
    """A child process running one kind of job; messages from it go to ``on_message`` (on a
    receiver thread of this process).

    The child is a fresh interpreter (``python -m app.console.robustness KIND FD``, as the
    session process is started), not multiprocessing's spawn (which would re-run the caller's
    main script and start a resource tracker); it stops by itself when this process goes (its
    end of the socket pair closes).

    Parameters
    ----------
    kind : str
        ``"mc"`` (:func:`mc_main`) or ``"tune"`` (:func:`tune_main`).
    params : Params
        The design model, sent to the child first.
    on_message : callable
    name : str
    """

    def __init__(self, kind: str, params, on_message: Callable[[tuple], None], name: str):
        if kind not in CHILDREN:
            raise ValueError(f"unknown job kind {kind!r}")
        mine, theirs = socket.socketpair()
        root = str(Path(__file__).resolve().parent.parent.parent)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "app.console.robustness", kind, str(theirs.fileno())],
            pass_fds=(theirs.fileno(),), env=env, stdin=subprocess.DEVNULL)
        theirs.close()
        self._conn = Connection(mine.detach())
        self._lock = threading.Lock()
        self._on_message = on_message
        self.send(("init", params))
        self._thread = threading.Thread(target=self._receive, name=f"{name}-receiver",
                                        daemon=True)
        self._thread.start()

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    def send(self, msg: tuple) -> bool:
        """Send to the child; False if it is gone (a GUI callback must never raise)."""
        try:
            with self._lock:
                self._conn.send(msg)
            return True
        except (OSError, ValueError):
            return False

    def pause(self) -> None:
        """Stop the child where it is (``SIGSTOP``) until :meth:`resume`."""
        self._signal(signal.SIGSTOP)

    def resume(self) -> None:
        """Let a paused child go on (``SIGCONT``; harmless if it was not paused)."""
        self._signal(signal.SIGCONT)

    def _signal(self, sig: int) -> None:
        if self.alive:
            try:
                os.kill(self._proc.pid, sig)
            except ProcessLookupError:  # gone meanwhile
                pass

    def _receive(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                return
            try:
                self._on_message(msg)
            except Exception:  # noqa: BLE001 - a display problem must not end the receiver
                pass

    def stop(self, timeout: float = 2.0) -> None:
        """Ask the child to stop; kill it after ``timeout`` (it holds nothing to save)."""
        stop_all([self], timeout)


def stop_all(procs: list[JobProcess], timeout: float = 2.0) -> None:
    """Stop children together: ask all, wait ``timeout`` in all, then kill those left."""
    for p in procs:
        p.resume()  # a paused child cannot read its stop
        p.send(("stop",))
    end = time.monotonic() + timeout
    for p in procs:
        try:
            p._proc.wait(timeout=max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p._proc.kill()
            p._proc.wait(timeout=5.0)
        p._conn.close()


def _child_main(kind: str, conn: Connection) -> None:
    from app import runtime
    runtime.ignore_interrupts()  # the parent decides when we stop
    try:
        msg = conn.recv()
    except (EOFError, OSError, ValueError):
        return
    if msg[0] == "init":
        try:
            CHILDREN[kind](conn, msg[1])
        except (ConnectionError, EOFError):  # the console has gone: nobody to answer
            pass


class _Outbox:
    """A stand-in for the children: what would have been sent, and whether it is paused."""

    def __init__(self, sent: list):
        self.sent = sent
        self.paused = False

    def send(self, msg: tuple) -> bool:
        self.sent.append(msg)
        return True

    def pause(self) -> None:
        self.paused = True

    def resume(self) -> None:
        self.paused = False

    def stop(self) -> None:
        pass


# ---------------------------------------------------------------------------- the folder
class RobustnessPanel:
    """The "Robustness" folder (module docstring).

    Parameters
    ----------
    gui : viser GUI API, or None
        None builds no GUI (the jobs and their state only: tests, benchmarks).
    params : Params
        The design model (the console's).
    accept : callable
        ``accept(weights, client_id)`` loads tuned weights into the sliders (and redesigns as
        that client).
    current_weights : callable
        The sliders' LQG weights now (the tuning's start).
    spawn : bool
        Start the two child processes (False: messages are kept in ``sent``, for tests that
        drive :meth:`receive` themselves).
    """

    def __init__(self, gui, params, accept: Callable[[dict, int | None], None],
                 current_weights: Callable[[], dict], spawn: bool = True,
                 hardware: bool = False):
        self.params = params
        self._target = "the design to send" if hardware else "the design in force"
        """What "Run Monte Carlo" flies: with the robot the candidate, else the running one."""
        self._accept = accept
        self._current = current_weights
        self._lock = threading.Lock()
        self._job = 0
        self._tune_job = 0
        self.requested_at: dict[int, float] = {}
        self.mc: dict | None = None  # the latest summary of the latest job
        self.mc_job = 0
        self.mc_error = ""
        self.mc_latency_s: float | None = None  # request -> all robots, of the last done job
        self.mc_first_s: float | None = None  # request -> first chunk shown
        self.mc_controller = ""
        self.mc_done_jobs = 0
        self._last_data: dict | None = None
        self._in_force: tuple[str, dict | None] = ("lqg", None)
        """The running controller and the weights or gains of its design in force."""
        self.mc_started: dict | None = None
        """The latest job's request: job, controller, what it flies, when (perf_counter)."""
        self.mc_previous = ""
        """A line on the result before the latest request (shown while it runs)."""
        self.tune_started_at: float | None = None
        self.tune_spec_text = ""
        self.accepted_note = ""
        self.tune_state: dict | None = None
        self.tune_result: dict | None = None
        self.tune_error = ""
        self.tune_paused_at: float | None = None
        """When the running tuning was paused for a Monte Carlo (``time.perf_counter``), or
        None."""
        self._dirty = True
        self._shown_hist = None
        self.sent: list[tuple] = []
        if spawn:
            self.mc_proc = JobProcess("mc", params, self.receive, "rada-montecarlo")
            self.tune_proc = JobProcess("tune", params, self.receive, "rada-tune")
        else:
            self.mc_proc = self.tune_proc = _Outbox(self.sent)
        self.handles = self._build(gui) if gui is not None else None

    # ---------------------------------------------------------------- GUI
    def _build(self, gui) -> dict:
        from viser import uplot
        h: dict = {}
        with gui.add_folder("Robustness", expand_by_default=False):
            gui.add_markdown("*Each design flown on 200 robots drawn from the parameters' "
                             "uncertainty, through the step test of both axes (the same robots "
                             "every time); Tune searches weights that meet a spec.*")
            h["auto"] = gui.add_checkbox("Monte Carlo after each redesign", True,
                                         hint="off the loop, in a process of its own")
            h["robots"] = gui.add_number("robots", MC_ROBOTS, min=10, max=5000, step=10)
            labels = [metric_title(m) for m in METRIC_KEYS]
            h["metric"] = gui.add_dropdown("histogram", labels,
                                           initial_value=metric_title("reject_accel_s"))
            h["metric"].on_update(lambda e: self._touch())
            h["run"] = gui.add_button("Run Monte Carlo",
                                      hint=("the design to send: the last one made in the "
                                            "folders" if self._target == "the design to send"
                                            else "the controller running now, with its design "
                                                 "in force"))
            h["run"].on_click(lambda e: e.client and self.request(*self._in_force,
                                                                  what=self._target))
            h["summary"] = gui.add_markdown("Monte Carlo: starting...")
            empty = np.zeros(2)
            scales = {"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)}
            h["hist"] = gui.add_uplot(
                (empty, empty, empty),
                (uplot.Series(label="value"),
                 uplot.Series(label="x axis", stroke="#d62728", width=1.5),
                 uplot.Series(label="y axis", stroke="#1f77b4", width=1.5)),
                title="robots per bin", scales=scales, aspect=2.0)
            with gui.add_folder("Tune", expand_by_default=False):
                h["spec"] = gui.add_text("spec (TOML)", DEFAULT_SPEC, multiline=True,
                                         hint="[max] and [min] tables of step-test metrics")
                h["robust"] = gui.add_number("robust robots (0: nominal)", 0, min=0, max=200,
                                             step=1)
                h["budget"] = gui.add_number("budget [s]", 60.0, min=1.0, max=3600.0,
                                             step=1.0)
                h["start"] = gui.add_button("Start tuning")
                h["start"].on_click(lambda e: e.client and self.start_tune(
                    h["spec"].value, float(h["budget"].value), int(h["robust"].value)))
                h["cancel"] = gui.add_button("Cancel tuning", disabled=True)
                h["cancel"].on_click(lambda e: e.client and self.cancel_tune())
                h["tune_md"] = gui.add_markdown("Type a spec and press **Start tuning**.")
                h["accept"] = gui.add_button("Accept tuned weights", disabled=True,
                                             color="green")
                h["accept"].on_click(lambda e: e.client and self.accept(e.client_id))
                h["discard"] = gui.add_button("Discard", disabled=True)
                h["discard"].on_click(lambda e: e.client and self.discard())
        return h

    def _touch(self) -> None:
        with self._lock:
            self._dirty = True

    # ---------------------------------------------------------------- Monte Carlo
    def redesigned(self, controller: str, data: dict | None,
                   what: str = "the design just made") -> int | None:
        """A design is in force (at the start, after each redesign): a Monte Carlo of it, if
        "after each redesign" is on (its job; ``None`` if off)."""
        self._last_data = data
        h = self.handles
        if h is None or h["auto"].value:
            return self.request(controller, data, what=what)
        return None

    def in_force(self, controller: str, data: dict | None) -> None:
        """What "Run Monte Carlo" flies: the running controller and its design in force (with
        the robot: the design to send)."""
        self._in_force = (controller, data)

    def request(self, controller: str, data: dict | None, robots: int | None = None,
                what: str = "") -> int:
        """Start a Monte Carlo of ``controller`` with ``data`` (replacing any running)."""
        h = self.handles
        n = int(robots if robots is not None else (h["robots"].value if h else MC_ROBOTS))
        n = max(1, n)
        with self._lock:
            self._job += 1
            job = self._job
            self.requested_at[job] = time.perf_counter()
            if self.mc is not None and self.mc["done"] == self.mc["total"]:
                self.mc_previous = (f"previous: {self.mc_controller} "
                                    f"{100 * self.mc['success_rate']:.1f} % success")
            self.mc_controller = controller
            self.mc_started = {"job": job, "controller": controller, "robots": n,
                               "what": what, "at": self.requested_at[job], "data": data}
            self.mc, self.mc_error = None, ""
            self._dirty = True
            tuning = self.tune_state is not None
            if tuning and self.tune_paused_at is None:
                self.tune_paused_at = self.requested_at[job]
        if tuning:  # the answer to this change first
            self.tune_proc.pause()
        self.mc_proc.send(("mc", job, controller, data, n))
        return job

    def gate_state(self) -> tuple[dict | None, dict | None, str, int]:
        """(latest request, its summary, error, the summary's job): what the "Send to robot"
        gate reads (``app.console.tuning.send_gate``)."""
        with self._lock:
            return self.mc_started, self.mc, self.mc_error, self.mc_job

    def check_pause(self, now: float | None = None) -> None:
        """Resume a tuning paused for longer than :data:`MAX_TUNE_PAUSE_S` (at ``now``,
        ``time.perf_counter`` by default)."""
        now = time.perf_counter() if now is None else now
        with self._lock:
            late = (self.tune_paused_at is not None
                    and now - self.tune_paused_at > MAX_TUNE_PAUSE_S)
            if late:
                self.tune_paused_at = None
        if late:
            self.tune_proc.resume()

    def _resume_tuning(self) -> None:
        """The lock held: the Monte Carlo it waited for has answered."""
        if self.tune_paused_at is not None:
            self.tune_paused_at = None
            self.tune_proc.resume()

    def receive(self, msg: tuple) -> None:
        """A child's message (on the receiver thread): the state the folder shows."""
        kind, job, payload = msg
        now = time.perf_counter()
        with self._lock:
            if kind.startswith("mc"):
                if job != self._job:
                    return  # an older request's answer
                t_req = self.requested_at.get(job, now)
                if job != self.mc_job:
                    self.mc_first_s = now - t_req
                self.mc_job = job
                if kind == "mc_error":
                    self.mc_error, self.mc = payload, None
                    self._resume_tuning()
                else:
                    self.mc_error, self.mc = "", payload
                    if kind == "mc_done":
                        self.mc_latency_s = now - t_req
                        self.mc_done_jobs += 1
                        self._resume_tuning()
            elif kind.startswith("tune"):
                if job != self._tune_job:
                    return
                if kind == "tune_progress":
                    self.tune_state = payload
                elif kind == "tune_error":
                    self.tune_error, self.tune_state = payload, None
                    self._resume_tuning()
                else:
                    self.tune_result, self.tune_state = payload, None
                    self._resume_tuning()
            self._dirty = True

    # ---------------------------------------------------------------- tuning
    def start_tune(self, spec_text: str, budget: float, robust: int = 0) -> int:
        with self._lock:
            self._tune_job += 1
            job = self._tune_job
            self.tune_result, self.tune_error, self.accepted_note = None, "", ""
            self.tune_started_at = time.perf_counter()
            self.tune_spec_text = spec_text
            self.tune_state = {"generation": 0, "seconds": 0.0, "budget": budget,
                               "evaluations": 0, "score": math.nan}
            self._dirty = True
        self.tune_proc.send(("tune", job, spec_text, float(budget), int(robust),
                             self._current()))
        return job

    def cancel_tune(self) -> None:
        with self._lock:
            if self.tune_state is None:
                return  # nothing runs: nothing to cancel
            self._resume_tuning()  # a paused child could not read the cancel
            self.tune_state = {**self.tune_state, "cancelling": True}
            self._dirty = True
        self.tune_proc.send(("cancel",))

    def accept(self, client_id: int | None = None) -> bool:
        """Load the tuned weights into the sliders (only on the user's word: client
        ``client_id``'s, whose redesign it is)."""
        with self._lock:
            result, self.tune_result = self.tune_result, None
            self._dirty = True
        if result is None:
            return False
        self._accept({k: v for k, v in result["weights"].items() if k != "controller"},
                     client_id)
        with self._lock:
            self.accepted_note = (f"Accepted at {time.strftime('%H:%M:%S')}: the tuned "
                                  "weights are in the LQG sliders, and the LQG is redesigned "
                                  "with them (LQG weights shows the design).")
            self._dirty = True
        return True

    def discard(self) -> None:
        with self._lock:
            if self.tune_result is not None:
                self.accepted_note = "Discarded: the sliders are as they were."
            self.tune_result = None
            self._dirty = True

    # ---------------------------------------------------------------- display
    def update(self) -> None:
        """Redraw what changed (the dashboard's GUI thread, 10 Hz)."""
        self.check_pause()
        h = self.handles
        if h is None:
            return
        with self._lock:
            now = time.perf_counter()
            waiting = (self.mc_started is not None and self.mc is None and not self.mc_error) \
                or self.tune_state is not None  # a clock to move on
            if not self._dirty and not waiting:
                return
            self._dirty = False
            mc, err, ctrl = self.mc, self.mc_error, self.mc_controller
            latency = self.mc_latency_s
            started, previous = self.mc_started, self.mc_previous
            state, result, terr = self.tune_state, self.tune_result, self.tune_error
            t_start, note, spec_text = self.tune_started_at, self.accepted_note, \
                self.tune_spec_text
        metric = METRIC_KEYS[[metric_title(m) for m in METRIC_KEYS].index(h["metric"].value)]
        text = mc_text(ctrl, mc, err, latency, started, previous, now)
        if h["summary"].content != text:
            h["summary"].content = text
        if mc is not None:
            hist = histogram(mc["values"], metric)
            if hist is not None and hist != self._shown_hist:
                self._shown_hist = hist
                h["hist"].data = tuple(np.array(a) for a in hist)
                h["hist"].title = f"robots per bin: {metric_title(metric)}"
        ttext = tune_text(state, result, terr, None if t_start is None else now - t_start,
                          note, spec_text)
        if h["tune_md"].content != ttext:
            h["tune_md"].content = ttext
        h["accept"].disabled = result is None
        h["discard"].disabled = result is None
        h["start"].disabled = state is not None
        h["cancel"].disabled = state is None or bool(state.get("cancelling"))

    def close(self) -> None:
        """End both children (the console is closing): each is asked to stop and killed if it
        has not ended within :data:`CLOSE_WAIT_S`."""
        if isinstance(self.mc_proc, JobProcess):
            stop_all([self.mc_proc, self.tune_proc], timeout=CLOSE_WAIT_S)


def histogram(values: dict, metric: str, bins: int = HIST_BINS):
    """Staircase outlines of the robots per bin of ``metric``, per axis, over common bins:
    (edges, x counts, y counts) as tuples (None if no value)."""
    per_axis = {a: np.array([v for v in vals[metric] if v is not None], dtype=float)
                for a, vals in values.items()}
    allv = np.concatenate([v for v in per_axis.values()]) if per_axis else np.zeros(0)
    if allv.size == 0:
        return None
    lo, hi = float(allv.min()), float(allv.max())
    if hi <= lo:
        lo, hi = lo - 0.5 * max(abs(lo), 1e-3), hi + 0.5 * max(abs(hi), 1e-3)
    edges = np.linspace(lo, hi, bins + 1)
    xs = np.repeat(edges, 2)[1:-1]  # e0 e1 e1 e2 e2 ... : a staircase over the bins
    out = [tuple(float(x) for x in xs)]
    for a in ("x", "y"):
        counts = np.histogram(per_axis.get(a, np.zeros(0)), edges)[0]
        out.append(tuple(float(c) for c in np.repeat(counts, 2)))
    return tuple(out)


def mc_text(controller: str, mc: dict | None, error: str, latency: float | None,
            started: dict | None = None, previous: str = "", now: float | None = None) -> str:
    """The folder's summary in markdown: what runs and how far it is, or its result, or why
    it has none."""
    what = ""
    if started is not None:
        what = f" ({started['what']})" if started.get("what") else ""
    if error:
        return f"Monte Carlo of **{controller}**{what} **failed**: {error}"
    if mc is None:
        if started is None:
            return "Monte Carlo: none run yet."
        waited = "" if now is None else f", {now - started['at']:.0f} s ago"
        return (f"Monte Carlo of **{started['controller']}**{what}: **started**{waited}, "
                f"0 of {started['robots']} robots (the first run starts its process and "
                f"compiles: it takes longest)" + (f"\n\n{previous}" if previous else ""))
    done, total = mc["done"], mc["total"]
    state = (f"{done} robots in {mc['seconds']:.1f} s" if done == total else
             f"running: {done} of {total} robots, {mc['seconds']:.1f} s")
    falls = ", ".join(f"{a} {n}" for a, n in mc["falls"].items())
    lines = [f"Monte Carlo of **{controller}**{what}: {state}; success "
             f"{'so far ' if done != total else ''}**{100 * mc['success_rate']:.1f} %** "
             f"(falls: {falls})", "",
             "| p95 | x | y |", "|---|---:|---:|"]
    for m in SHOWN:
        cells = []
        for a in ("x", "y"):
            v = mc["p95"].get(a, {}).get(m)
            cells.append("never" if v is None else readable(v, 3))
        lines.append(f"| {metric_title(m)} | {cells[0]} | {cells[1]} |")
    if latency is not None and done == total:
        lines.append(f"\nlast: {latency:.2f} s from the change to all robots")
    elif previous:
        lines.append(f"\n{previous}")
    return "\n".join(lines)


STOPPED = {"met": "it met the spec", "budget": "the time budget was spent",
           "cma": "the search converged", "asked": "cancelled"}


def tune_text(state: dict | None, result: dict | None, error: str,
              elapsed: float | None = None, note: str = "", spec_text: str = "") -> str:
    """The tuning's progress or result in markdown."""
    if error:
        return f"Tuning **failed**: {error}"
    if state is not None:
        score = state["score"]
        if state.get("cancelling"):
            return "Tuning: **cancelling** (the current generation ends first)..."
        if state["generation"] == 0:
            waited = "" if elapsed is None else f" {elapsed:.0f} s ago"
            return (f"Tuning: **started**{waited}; the first generation's designs are being "
                    f"flown (budget {state['budget']:.0f} s).")
        return (f"Tuning: generation {state['generation']}, {state['evaluations']} designs, "
                f"{state['seconds']:.0f} of {state['budget']:.0f} s; best score "
                f"{'-' if not math.isfinite(score) else readable(score, 3)} (0 meets the spec)")
    if result is None:
        return note or "Type a spec and press **Start tuning**."
    verdict = ("**met** the spec" if result["met"] else
               f"did **not** meet the spec (score {readable(result['score'], 3)})")
    why = STOPPED.get(result["stopped"], result["stopped"])
    lines = [f"The tuning {verdict} after {result['evaluations']} designs in "
             f"{result['seconds']:.1f} s"
             + ("." if result["stopped"] == "met" else f"; it stopped because {why}."), "",
             "| metric | limit | x | y |", "|---|---:|---:|---:|"]
    metrics = result["metrics"] or {}
    spec = result.get("spec") or {"max": {}, "min": {}}
    names = list(spec.get("max", {})) + [m for m in spec.get("min", {})
                                         if m not in spec.get("max", {})]
    for m in names:
        limit = ", ".join(x for x in (
            f"≤ {readable(spec['max'][m], 3)}" if m in spec.get("max", {}) else "",
            f"≥ {readable(spec['min'][m], 3)}" if m in spec.get("min", {}) else "") if x)
        cells = [metrics.get(a, {}).get(m) for a in ("x", "y")]
        lines.append(f"| {metric_title(m)} | {limit} | " + " | ".join(
            "never" if v is None else readable(v, 3) for v in cells) + " |")
    weights = result.get("weights") or {}
    shown = [f"{k} = diag({', '.join(readable(v, 3) for v in weights[k])})"
             for k in ("Q_x", "Q_u", "Q_I", "Q_w", "Q_v") if k in weights]
    if shown:
        lines += ["", "Tuned weights:  ", "  \n".join(shown)]
    lines += ["", "**Accept tuned weights** loads them into the sliders; **Discard** keeps "
                  "the sliders as they are."]
    return "\n".join(lines)


__all__ = ["DEFAULT_SPEC", "JobProcess", "MC_ROBOTS", "RobustnessPanel", "histogram",
           "lowest_priority", "mc_main", "mc_spec", "mc_summary", "mc_text", "monte_carlo",
           "stop_all", "tune_main", "tune_text"]


if __name__ == "__main__":
    _child_main(sys.argv[1], Connection(int(sys.argv[2])))
