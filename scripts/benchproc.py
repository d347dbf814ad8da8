"""What the benchmark scripts share: signals, the processes they start, waiting, the run.

Used by ``benchmark_realtime.py`` and ``benchmark_recorder.py`` (``import benchproc``: Python
puts the directory of a script run by its path first on ``sys.path``):

* ``Interrupted`` and the signal handling: SIGINT/SIGTERM raise ``Interrupted``, but never in
  the middle of starting or stopping a process (held back until that is done).
* ``Processes``: every process started, with its log, stopped by its PID (SIGINT, then
  SIGKILL); ``tail`` of a log; ``wait_for`` and ``sleep_checking`` (waiting while the
  processes stay up).
* the run: ``prepare_run`` (signals, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, the work dir
  and the processes' environment), ``Run`` (interruptions and errors around the measurements,
  the work dir after), ``machine``, ``write_json``.
* the loop: ``make_weights`` (``simulate``), the params files (``params_files``,
  ``write_params_file``), ``node_argv`` and ``start_loop`` (the three nodes, one process
  each).
* ROS in this process: ``reliable_qos``, ``make_executor``, ``NodeThread`` (a node in its own
  context, spun in a thread).
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VENV_BIN = os.path.join(ROOT, '.venv', 'bin')
CONFIG = os.path.join(ROOT, 'config')
#: the loop's nodes, in the order they are started (the stage last)
LOOP_NODES = ('pi_compensator', 'fp_controller', 'nanocube_sim')
COMMON_PARAMS = os.path.join(CONFIG, 'common.yaml')
NODE_PARAMS = {n: os.path.join(CONFIG, f'{n}.yaml') for n in LOOP_NODES}


# =============================================================================================
# Signals
# =============================================================================================

class Interrupted(Exception):
    """SIGTERM or SIGINT to the benchmark: stop everything, then leave."""


_SIGNALS = {'protected': 0, 'pending': None}


class _Protected:
    """While inside, a SIGINT/SIGTERM is held back (raised on leaving): starting and stopping
    processes is never cut in the middle.
    """

    def __enter__(self) -> None:
        _SIGNALS['protected'] += 1

    def __exit__(self, *exc) -> None:
        _SIGNALS['protected'] -= 1
        if not _SIGNALS['protected'] and _SIGNALS['pending'] and exc[0] is None:
            name, _SIGNALS['pending'] = _SIGNALS['pending'], None
            raise Interrupted(name)


def _on_signal(signum, frame) -> None:
    name = signal.Signals(signum).name
    if _SIGNALS['protected']:
        _SIGNALS['pending'] = name
        return
    raise Interrupted(name)


# =============================================================================================
# Processes
# =============================================================================================

def tail(path: str, lines: int = 6) -> str:
    """The last lines of a log, on one line."""
    try:
        with open(path, encoding='utf-8', errors='replace') as handle:
            text = handle.read().strip().splitlines()[-lines:]
    except OSError:
        return '(no log)'
    return ' | '.join(text) or '(empty log)'


class Processes:
    """Processes started by the benchmark; every one is stopped by its PID."""

    def __init__(self, logdir: str, env: dict[str, str]) -> None:
        self.logdir = logdir
        self.env = env
        self.procs: list[tuple[str, subprocess.Popen, str]] = []

    def log_of(self, name: str) -> str:
        """The log file of ``name``."""
        return os.path.join(self.logdir, f'{name}.log')

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        """Start ``argv`` in its own session, output to ``<logdir>/<name>.log``."""
        log = self.log_of(name)
        with _Protected(), open(log, 'wb') as handle:
            proc = subprocess.Popen(argv, stdout=handle, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=self.env, cwd=ROOT,
                                    start_new_session=True)
            self.procs.append((name, proc, log))
        return proc

    def check_alive(self, except_for: subprocess.Popen | None = None) -> None:
        """Raise (with the log's tail) if a process (but ``except_for``) has ended."""
        for name, proc, log in self.procs:
            if proc is not except_for and proc.poll() is not None:
                raise RuntimeError(f'{name} exited with status {proc.returncode}: '
                                   f'{tail(log)}')

    def stop_one(self, proc: subprocess.Popen, timeout_s: float) -> int | None:
        """SIGINT one process, SIGKILL it after ``timeout_s``; its exit status."""
        with _Protected():
            if proc.poll() is None:
                try:
                    proc.send_signal(signal.SIGINT)
                except ProcessLookupError:
                    pass
                try:
                    proc.wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=5.0)
            return proc.returncode

    def stop_all(self, timeout_s: float = 5.0) -> None:
        """SIGINT every process, SIGKILL what is left after ``timeout_s``, reap them all."""
        with _Protected():
            self._stop_all(timeout_s)

    def _stop_all(self, timeout_s: float) -> None:
        for _, proc, _ in self.procs:
            if proc.poll() is None:
                try:
                    proc.send_signal(signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout_s
        for _, proc, _ in self.procs:
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for _, proc, _ in self.procs:
            if proc.poll() is None:
                try:
                    proc.kill()
                except ProcessLookupError:
                    pass
                try:
                    proc.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    pass
        self.procs = [(n, p, log) for n, p, log in self.procs if p.poll() is None]
        if self.procs:
            pids = ', '.join(f'{n} ({p.pid})' for n, p, _ in self.procs)
            print(f'[bench] warning: could not stop {pids}', file=sys.stderr)


def wait_for(procs: Processes, what: str, timeout_s: float, probe):
    """Poll ``probe()`` until it returns something true (returned), checking the processes
    stay up.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        got = probe()
        if got:
            return got
        procs.check_alive()
        if time.monotonic() > deadline:
            raise RuntimeError(f'timed out after {timeout_s:g} s waiting for {what}')
        time.sleep(0.05)


def sleep_checking(procs: Processes, seconds: float) -> None:
    """Sleep ``seconds``, checking the processes stay up (every 0.2 s)."""
    end = time.monotonic() + seconds
    while True:
        left = end - time.monotonic()
        if left <= 0:
            return
        time.sleep(min(0.2, left))
        procs.check_alive()


# =============================================================================================
# The run
# =============================================================================================

def check_executables(prog: str, names) -> bool:
    """Whether every one of ``names`` is in the venv (else an error, on stderr)."""
    for exe in names:
        if not os.access(os.path.join(VENV_BIN, exe), os.X_OK):
            print(f'{prog}: error: {VENV_BIN}/{exe} missing: run scripts/setup_venv.sh',
                  file=sys.stderr)
            return False
    return True


def prepare_run(workdir: str | None, prefix: str) -> tuple[str, dict[str, str]]:
    """SIGTERM and SIGINT raise ``Interrupted`` from now on; discovery on this host only (this
    process's own nodes, too); the work dir (``workdir``, else a new temp dir ``prefix*``) and
    the environment of the processes.
    """
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    workdir = workdir or tempfile.mkdtemp(prefix=prefix)
    os.makedirs(workdir, exist_ok=True)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONUNBUFFERED='1', RCUTILS_COLORIZED_OUTPUT='0')
    return workdir, env


def load_average() -> str:
    """The load averages, as printed."""
    return ' '.join(f'{x:.2f}' for x in os.getloadavg())


def add_workdir_options(ap, kept: str) -> None:
    """The options ``--workdir`` and ``--keep-logs`` (``Run`` reads them); ``kept``: what the
    work dir holds.
    """
    ap.add_argument('--workdir', help=f'keep {kept} here (default: a temp dir, removed unless '
                                      'something failed)')
    ap.add_argument('--keep-logs', action='store_true', help='keep the temp dir')


class Run:
    """The measurements of a run (``with Run(...) as run:``) and what is left after them.

    The block ends at an ``Interrupted`` or Ctrl-C (``interrupted``) or a ``RuntimeError``
    (``failed``), reported on stderr; on leaving it the signals of ``restore`` go back to
    their default handling. ``failed`` may also be set inside.
    """

    def __init__(self, opts, workdir: str, restore: tuple[int, ...]) -> None:
        self.opts = opts
        self.workdir = workdir
        self.restore = restore
        self.failed = False
        self.interrupted = False

    def __enter__(self) -> Run:
        return self

    def __exit__(self, typ, exc, tb) -> bool:
        try:
            if typ is not None and issubclass(typ, (Interrupted, KeyboardInterrupt)):
                self.interrupted = True
                print(f'\n[bench] interrupted ({exc or "Ctrl-C"}): every process stopped',
                      file=sys.stderr)
                return True
            if typ is not None and issubclass(typ, RuntimeError):
                self.failed = True
                print(f'[bench] error: {exc}', file=sys.stderr)
                return True
            return False
        finally:
            for signum in self.restore:
                signal.signal(signum, signal.SIG_DFL)

    def discard_workdir(self) -> None:
        """Remove the work dir, unless given (``--workdir``) or to keep (``--keep-logs``)."""
        if not self.opts.workdir and not self.opts.keep_logs:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def finish(self) -> int:
        """The work dir removed, or kept (and said) if something failed; the exit status."""
        if self.failed:
            print(f'[bench] logs kept in {self.workdir}', file=sys.stderr)
            return 1
        self.discard_workdir()
        return 0


def machine(load_before: tuple[float, float, float]) -> dict:
    """The machine, for the JSON document."""
    return {'cpus': os.cpu_count(), 'platform': platform.platform(),
            'python': platform.python_version(), 'load_average_before': load_before,
            'load_average_after': os.getloadavg()}


def write_json(path: str, doc: dict) -> None:
    """Write ``doc`` to ``path`` (``--json``), and say so."""
    with open(path, 'w', encoding='utf-8') as handle:
        json.dump(doc, handle, indent=2)
    print(f'[bench] wrote {path}')


# =============================================================================================
# The loop's processes
# =============================================================================================

def make_weights(workdir: str, env: dict[str, str], timeout_s: float) -> str:
    """Identify the PI weights once (``simulate --out DIR --quiet``)."""
    out = os.path.join(workdir, 'sim')
    procs = Processes(workdir, env)
    try:
        proc = procs.start('simulate', [os.path.join(VENV_BIN, 'simulate'), '--out', out,
                                        '--quiet'])
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f'simulate did not finish within {timeout_s:g} s') from None
    finally:
        procs.stop_all()
    path = os.path.join(out, 'pi_weights.yaml')
    if proc.returncode != 0 or not os.path.exists(path):
        raise RuntimeError(f'simulate failed ({proc.returncode}): '
                           f'{tail(procs.log_of("simulate"))}')
    return path


def params_files(*paths: str) -> list[str]:
    """``--params-file P`` for every path, in order (the last wins)."""
    out = []
    for p in paths:
        out += ['--params-file', p]
    return out


def write_params_file(path: str, text: str) -> str:
    """Write a params file; its path."""
    with open(path, 'w', encoding='utf-8') as handle:
        handle.write(text)
    return path


def node_argv(exe: str, *paths: str) -> list[str]:
    """The venv's ``exe`` with ``--ros-args`` and the params files ``paths``."""
    return [os.path.join(VENV_BIN, exe), '--ros-args', *params_files(*paths)]


def start_loop(procs: Processes, weights: str, overrides: str) -> dict[str, subprocess.Popen]:
    """The loop as three processes (``config/`` files, then ``overrides``), by node name."""
    started = {
        'pi_compensator': procs.start('pi_compensator', node_argv(
            'pi_compensator', COMMON_PARAMS, NODE_PARAMS['pi_compensator'], weights,
            overrides)),
        'fp_controller': procs.start('fp_controller', node_argv(
            'fp_controller', COMMON_PARAMS, NODE_PARAMS['fp_controller'], overrides)),
    }
    time.sleep(1.0)                           # the peers up before the stage's timer starts
    started['nanocube_sim'] = procs.start('nanocube_sim', node_argv(
        'nanocube_sim', COMMON_PARAMS, NODE_PARAMS['nanocube_sim'], overrides))
    return started


# =============================================================================================
# ROS in this process
# =============================================================================================

def reliable_qos(depth: int):
    """Reliable, volatile, keep the last ``depth``."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                      depth=depth, durability=DurabilityPolicy.VOLATILE)


def make_executor(context=None):
    """An ``EventsExecutor`` where rclpy has one, else a ``SingleThreadedExecutor``; and which
    (``'events'`` or ``'single'``).
    """
    try:
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context), 'events'
    except ImportError:
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context), 'single'


class NodeThread:
    """A node in a context of its own (no signal handlers), spun by ``start_spinning`` in a
    daemon thread until ``close``.
    """

    #: what ``close`` ignores from the executor's shutdown and the node's destruction
    close_errors: tuple[type[BaseException], ...] = ()

    def __init__(self, domain_id: int, name: str) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        self._rclpy = rclpy
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.ctx)

    def start_spinning(self, executor) -> None:
        """Add the node to ``executor`` (of ``self.ctx``) and spin it in a thread."""
        self.ex = executor
        self.ex.add_node(self.node)
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop and self.ctx.ok():
            try:
                self.ex.spin_once(timeout_sec=0.1)
            except Exception:                 # context shut down under us
                break

    def close(self) -> None:
        """Stop the spin thread and the context."""
        self._stop = True
        self.thread.join(timeout=3.0)
        try:
            self.ex.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        except self.close_errors:
            pass
        finally:
            self._rclpy.try_shutdown(context=self.ctx)
