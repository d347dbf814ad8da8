"""Benchmark of the bag recorder (``stage_recorder``) on the running 1 kHz control loop.

For each clock mode (``lockstep``, the default of the nodes, and ``realtime``:
``clock_mode: realtime`` and ``use_sim_time: false`` for ``nanocube_sim``, ``fp_controller``
and ``pi_compensator``) the loop runs as three processes, then ``stage_recorder`` records it
into a bag (``--storage mcap|sqlite3``) for a fixed window (``--duration``, default 10 s),
and is stopped with SIGINT so that it closes the bag.

Figures, per mode, over the measurement window (wall [t0, t1], sampled around a plain sleep,
mapped to the sample stamps [s0, s1] the loop published in it, and intersected per topic with
the recorder's own window [first recorded stamp, last recorded stamp]):

* published: messages per per-sample topic (``position``, ``force``,
  ``ground_truth/joint_states``, ``control_effort``, ``voltage``, ``controller_state``,
  ``/clock``). The stage publishes every sample k once, so for its topics the count is exact
  from the stamps (``round((last - first) / dt) + 1``) and is cross-checked against a reliable
  deep-queue watcher subscribed from this process (raw, no deserialisation); for the
  controller's and compensator's topics it is what the watcher received.
* recorded: messages of the topic in the bag (``rosbags``) inside that window; ``bag_counts``
  and the recorder's ``recording.json`` (counts, gaps) are compared for the whole bag.
* dropped: published - recorded inside the window; recorder gaps: the recorder's own count of
  missing samples (``recording.json``, whole recording, sample topics).
* CPU: utime + stime (``/proc/<pid>/stat``, fields 14 and 15) of the recorder and of every
  loop process at t0 and t1: the recorder in % of one core, and its share of the total of
  all those processes (recorder included).

Every mode runs on its own ``ROS_DOMAIN_ID`` (``--domain-base`` + index) with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``; every process started here is stopped by its PID
(SIGINT, then SIGKILL) whatever happens. Nothing downloads.

Usage::

    scripts/benchmark_recorder.sh [--duration 10] [--storage mcap|sqlite3] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import sys
import time

import benchproc
from benchproc import LOOP_NODES, Processes, sleep_checking, tail, wait_for

#: per-sample topics (full names) and whether the stage publishes them (one per sample k)
SAMPLE_TOPICS = (('/position', True), ('/force', True), ('/ground_truth/joint_states', True),
                 ('/control_effort', False), ('/voltage', False), ('/controller_state', False),
                 ('/clock', True))
TOPIC_TYPES = {
    '/position': 'geometry_msgs.msg:PointStamped',
    '/force': 'geometry_msgs.msg:WrenchStamped',
    '/ground_truth/joint_states': 'sensor_msgs.msg:JointState',
    '/control_effort': 'geometry_msgs.msg:WrenchStamped',
    '/voltage': 'geometry_msgs.msg:Vector3Stamped',
    '/controller_state': 'sensor_msgs.msg:JointState',
    '/clock': 'rosgraph_msgs.msg:Clock',
}
CLK_TCK = os.sysconf('SC_CLK_TCK')


# =============================================================================================
# CPU time
# =============================================================================================

def cpu_ticks(pid: int) -> int | None:
    """CPU time (utime + stime, clock ticks) of a process: /proc/<pid>/stat fields 14, 15."""
    try:
        with open(f'/proc/{pid}/stat', encoding='ascii', errors='replace') as handle:
            text = handle.read()
    except OSError:
        return None
    fields = text[text.rindex(')') + 2:].split()     # fields from 3 (state) on
    return int(fields[11]) + int(fields[12])           # 14 utime, 15 stime


# =============================================================================================
# The watcher: counts what the loop publishes
# =============================================================================================

def _stamp_of(data: bytes) -> int:
    """Header stamp (ns) of a serialized message whose first field is a stamp or header."""
    fmt = '<iI' if data[1] == 1 else '>iI'
    sec, nsec = struct.unpack_from(fmt, data, 4)
    return sec * 1_000_000_000 + nsec


class Watcher(benchproc.NodeThread):
    """Raw, reliable, deep-queue subscriptions to the per-sample topics, in its own context
    and thread; keeps every stamp (and, for ``/position``, the wall time it arrived).
    """

    close_errors = (Exception,)

    def __init__(self, domain_id: int, topics: list[str], depth: int) -> None:
        import importlib

        super().__init__(domain_id, 'benchmark_recorder_watch')
        qos = benchproc.reliable_qos(depth)
        self.stamps: dict[str, list[int]] = {t: [] for t in topics}
        self.position_wall: list[float] = []           # arrival time of each /position
        for topic in topics:
            mod, cls = TOPIC_TYPES[topic].split(':')
            msg_type = getattr(importlib.import_module(mod), cls)
            self.node.create_subscription(msg_type, topic, self._callback(topic), qos,
                                          raw=True)
        ex, self.executor_kind = benchproc.make_executor(self.ctx)
        self.start_spinning(ex)

    def _callback(self, topic: str):
        stamps = self.stamps[topic]
        if topic == '/position':
            walls = self.position_wall

            def on_position(data: bytes) -> None:
                walls.append(time.monotonic())
                stamps.append(_stamp_of(data))
            return on_position

        def on_message(data: bytes) -> None:
            stamps.append(_stamp_of(data))
        return on_message

    def subscribed(self, topic: str, node_name: str) -> bool:
        """Whether the graph shows a subscription of ``node_name`` on ``topic``."""
        return any(i.node_name == node_name
                   for i in self.node.get_subscriptions_info_by_topic(topic))


# =============================================================================================
# One mode
# =============================================================================================

def write_overrides(logdir: str, mode: str, bag: str, storage: str) -> tuple[str, str]:
    """The loop's override params file and the recorder's, both passed LAST."""
    text = '# written by scripts/benchmark_recorder.py\n'
    if mode == 'realtime':
        for node in LOOP_NODES:
            text += (f'{node}:\n  ros__parameters:\n    clock_mode: realtime\n'
                     '    use_sim_time: false\n')
    else:                                    # lockstep: the nodes' defaults, stated
        for node in LOOP_NODES:
            text += f'{node}:\n  ros__parameters:\n    clock_mode: lockstep\n'
    loop = benchproc.write_params_file(os.path.join(logdir, 'loop_overrides.yaml'), text)
    rec = benchproc.write_params_file(
        os.path.join(logdir, 'recorder.yaml'),
        '# written by scripts/benchmark_recorder.py\n'
        f'stage_recorder:\n  ros__parameters:\n    bag_path: {json.dumps(bag)}\n'
        f'    storage: {storage}\n'
        '    record_parameters_of: [nanocube_sim, fp_controller, pi_compensator]\n')
    return loop, rec


def read_bag(bag: str, topics: list[str]) -> dict[str, list[int]]:
    """Bag timestamps (= header stamps) of the sample topics."""
    from rosbags.rosbag2 import Reader
    out: dict[str, list[int]] = {t: [] for t in topics}
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic in out]
        for conn, stamp, _ in reader.messages(connections=conns):
            out[conn.topic].append(stamp)
    return out


def run_mode(opts, mode: str, procs: Processes, weights: str, domain: int) -> dict:
    """The loop in ``mode`` with the recorder, measured over ``opts.duration``."""
    from piezo_fp_control.bagtools import bag_counts

    logdir = procs.logdir
    bag = os.path.join(logdir, 'bag')
    loop_over, rec_over = write_overrides(logdir, mode, bag, opts.storage)
    topics = [t for t, _ in SAMPLE_TOPICS] if opts.watch == 'all' else ['/position']
    watcher = Watcher(domain, topics, opts.watch_depth)
    try:
        pids = benchproc.start_loop(procs, weights, loop_over)

        def flowing() -> bool:
            pos = watcher.stamps['/position']
            return len(pos) > 50 and (opts.watch != 'all' or len(watcher.stamps['/voltage']) > 50)
        wait_for(procs, 'the loop to run (position and voltage samples)',
                 opts.startup_timeout, flowing)
        sleep_checking(procs, opts.settle)

        rec = procs.start('stage_recorder', benchproc.node_argv(
            'stage_recorder', benchproc.COMMON_PARAMS, rec_over))
        rec_topics = [t for t, _ in SAMPLE_TOPICS]
        wait_for(procs, 'the recorder to subscribe', opts.startup_timeout,
                 lambda: all(watcher.subscribed(t, 'stage_recorder') for t in rec_topics))
        sleep_checking(procs, opts.settle)    # matching done, parameters collected

        all_pids = {name: p.pid for name, p in pids.items()}
        all_pids['stage_recorder'] = rec.pid
        all_pids['benchmark (watcher)'] = os.getpid()
        c0 = {n: cpu_ticks(pid) for n, pid in all_pids.items()}
        t0 = time.monotonic()
        sleep_checking(procs, opts.duration)
        c1 = {n: cpu_ticks(pid) for n, pid in all_pids.items()}
        t1 = time.monotonic()
        # What the loop stamped <= s1 but sent after t1 (the controller's answers to the last
        # samples) reaches the recorder before it is stopped.
        sleep_checking(procs, opts.tail_grace)

        code = procs.stop_one(rec, opts.stop_timeout)
        rec_out = tail(procs.log_of('stage_recorder'), 3)
        if code != 0:
            raise RuntimeError(f'stage_recorder exited with status {code}: {rec_out}')
        procs.check_alive(except_for=rec)
    finally:
        watcher.close()
        procs.stop_all()

    # -- what was recorded ---------------------------------------------------------------------
    if not os.path.exists(os.path.join(bag, 'metadata.yaml')):
        raise RuntimeError(f'the recorder left no complete bag in {bag}: {rec_out}')
    with open(os.path.join(bag, 'recording.json'), encoding='utf-8') as handle:
        report = json.load(handle)
    counts_bag = bag_counts(bag)
    recorded_stamps = read_bag(bag, [t for t, _ in SAMPLE_TOPICS])

    # -- the measurement window in stamps ------------------------------------------------------
    walls, pos = watcher.position_wall, watcher.stamps['/position']
    n = min(len(walls), len(pos))
    in_win = [pos[i] for i in range(n) if t0 <= walls[i] <= t1]
    if len(in_win) < 2:
        raise RuntimeError('no position samples in the measurement window')
    s0, s1 = min(in_win), max(in_win)
    dt_ns = 1_000_000                         # 1 kHz (config/common.yaml control_rate_hz)

    per_topic = {}
    for topic, from_stage in SAMPLE_TOPICS:
        rec_all = recorded_stamps[topic]
        rel = topic.lstrip('/')
        entry = {'bag_count': counts_bag.get(topic, 0),
                 'recorder_count': report['counts'].get(rel, report['counts'].get(topic)),
                 'recorder_gaps': report['gaps'].get(rel, report['gaps'].get(topic, 0))}
        watched = watcher.stamps.get(topic)
        # The recorder runs before t0 and after t1, so the window is [s0, s1]; only a topic
        # the recorder matched late starts at its first recorded stamp (noted).
        lo, hi = (max(s0, min(rec_all)), s1) if rec_all else (s0, s1)
        entry['window_stamps_ns'] = [lo, hi]
        entry['matched_late_ns'] = lo - s0
        if rec_all:
            entry['recorded_stamps_ns'] = [min(rec_all), max(rec_all)]
        if watched:
            entry['watched_stamps_ns'] = [min(watched), max(watched)]
        recorded = sum(1 for s in rec_all if lo <= s <= hi)
        seen = None if watched is None else sum(1 for s in watched if lo <= s <= hi)
        if from_stage and hi >= lo and (rec_all or (seen or 0) > 0):
            exact = round((hi - lo) / dt_ns) + 1
            published = exact
            entry['watcher_count'] = seen
            entry['watcher_lost'] = None if seen is None else exact - len(
                {s for s in watched if lo <= s <= hi})
        elif watched is not None:
            published = seen
            entry['watcher_count'] = seen
        else:
            published = None
        if topic == '/clock' and mode == 'realtime' and not rec_all and not seen:
            published = 0                     # the realtime stage publishes no /clock
        entry.update(published=published, recorded=recorded,
                     dropped=None if published is None else published - recorded,
                     recorded_unique=len({s for s in rec_all if lo <= s <= hi}))
        # the brief's literal window: [first recorded stamp, last recorded stamp]
        if rec_all and watched is not None:
            a, b = min(rec_all), max(rec_all)
            entry['recording_window'] = {
                'published_seen': sum(1 for s in watched if a <= s <= b),
                'recorded': len(rec_all)}
        per_topic[topic] = entry

    seconds = t1 - t0
    ticks = {k: (c1[k] - c0[k]) if c0[k] is not None and c1[k] is not None else None
             for k in c0}
    cpu_pct = {k: None if v is None else 100.0 * v / CLK_TCK / seconds for k, v in ticks.items()}
    loop_ticks = sum(ticks[n] or 0 for n in LOOP_NODES)
    rec_ticks = ticks['stage_recorder'] or 0
    samples = per_topic['/position']['published']
    known = [e for e in per_topic.values() if e['published'] is not None]
    return {
        'mode': mode, 'domain_id': domain, 'storage': opts.storage,
        'seconds': round(seconds, 3), 'samples': samples,
        'samples_per_s': samples / seconds,
        'sim_seconds': (s1 - s0) / 1e9,
        'published': sum(e['published'] for e in known),
        'recorded': sum(e['recorded'] for e in known),
        'dropped': sum(e['dropped'] for e in known),
        'recorder_gaps': sum(int(v) for v in report['gaps'].values()),
        'recorder_cpu_pct_core': cpu_pct['stage_recorder'],
        'loop_cpu_pct_core': 100.0 * loop_ticks / CLK_TCK / seconds,
        'recorder_share_of_total_pct': (100.0 * rec_ticks / (rec_ticks + loop_ticks)
                                        if rec_ticks + loop_ticks else None),
        'recorder_pct_of_loop': 100.0 * rec_ticks / loop_ticks if loop_ticks else None,
        'cpu_pct_core': cpu_pct,
        'bag_counts_match_recorder': all(
            e['bag_count'] == e['recorder_count'] for e in per_topic.values()
            if e['recorder_count'] is not None),
        'recorder_message': rec_out,
        'recorder_report': report,
        'bag_counts': counts_bag,
        'topics': per_topic,
        'watcher_executor': watcher.executor_kind,
    }


# =============================================================================================
# The driver
# =============================================================================================

def _f(value, fmt: str) -> str:
    return '-' if value is None else format(value, fmt)


def table(rows: list[dict]) -> str:
    """The summary table, then one line per topic."""
    head = (f'{"mode":<9} {"seconds":>7} {"samples/s":>9} {"published":>9} {"recorded":>9} '
            f'{"dropped":>7} {"rec gaps":>8} {"rec CPU %core":>13} {"loop CPU %core":>14} '
            f'{"rec % of total":>14}')
    lines = [head, '-' * len(head)]
    for r in rows:
        if 'error' in r:
            lines.append(f'{r["mode"]:<9} FAILED: {r["error"]}')
            continue
        lines.append(f'{r["mode"]:<9} {r["seconds"]:>7.2f} {r["samples_per_s"]:>9.1f} '
                     f'{r["published"]:>9d} {r["recorded"]:>9d} {r["dropped"]:>7d} '
                     f'{r["recorder_gaps"]:>8d} {_f(r["recorder_cpu_pct_core"], ".1f"):>13} '
                     f'{_f(r["loop_cpu_pct_core"], ".1f"):>14} '
                     f'{_f(r["recorder_share_of_total_pct"], ".1f"):>14}')
    lines += ['', 'per topic (published / recorded / dropped in the window; recorder gaps):']
    for r in rows:
        if 'error' in r:
            continue
        parts = []
        for topic, e in r['topics'].items():
            parts.append(f'  {r["mode"]:<9} {topic:<27} {_f(e["published"], "d"):>7} '
                         f'{e["recorded"]:>7d} {_f(e["dropped"], "d"):>6} '
                         f'{int(e["recorder_gaps"] or 0):>6d}')
        lines += parts
    return '\n'.join(lines)


def notes(row: dict) -> list[str]:
    """What makes a row's figures less than exact."""
    out = []
    if 'error' in row:
        return out
    for topic, e in row['topics'].items():
        if e.get('matched_late_ns'):
            out.append(f'{topic}: the recorder matched it {e["matched_late_ns"] / 1e6:.0f} ms '
                       'into the window (counted from its first recorded stamp)')
        if e.get('watcher_lost'):
            out.append(f'{topic}: the watcher missed {e["watcher_lost"]} samples (published '
                       'is exact from the stamps)')
        if e['recorder_count'] is not None and e['bag_count'] != e['recorder_count']:
            out.append(f'{topic}: bag has {e["bag_count"]} messages, recording.json says '
                       f'{e["recorder_count"]}')
        if e['recorded'] != e['recorded_unique']:
            out.append(f'{topic}: {e["recorded"] - e["recorded_unique"]} repeated stamps '
                       'recorded in the window')
    return out


def driver(opts) -> int:
    """Run every mode, print the table."""
    modes = [m.strip() for m in opts.modes.split(',') if m.strip()]
    if not modes or any(m not in ('lockstep', 'realtime') for m in modes):
        print(f'benchmark_recorder: error: bad --modes {opts.modes!r}', file=sys.stderr)
        return 2
    if not benchproc.check_executables('benchmark_recorder',
                                       (*LOOP_NODES, 'stage_recorder', 'simulate')):
        return 2
    workdir, base_env = benchproc.prepare_run(opts.workdir, 'piezo_bench_rec_')
    print(f'[bench] recorder ({opts.storage}) on the 1 kHz loop, modes {", ".join(modes)}, '
          f'{opts.duration:g} s each; {os.cpu_count()} CPUs, load average '
          f'{benchproc.load_average()}; work dir {workdir}', flush=True)
    rows: list[dict] = []
    load_before = os.getloadavg()
    with benchproc.Run(opts, workdir, restore=(signal.SIGINT, signal.SIGTERM)) as run:
        weights = benchproc.make_weights(workdir, base_env, timeout_s=900)
        for index, mode in enumerate(modes):
            domain = opts.domain_base + index
            logdir = os.path.join(workdir, mode)
            os.makedirs(logdir, exist_ok=True)
            procs = Processes(logdir, dict(base_env, ROS_DOMAIN_ID=str(domain)))
            print(f'[bench] {mode} (ROS_DOMAIN_ID={domain}) ...', end='', flush=True)
            t_start = time.monotonic()
            try:
                row = run_mode(opts, mode, procs, weights, domain)
                print(f' {row["samples"]} samples in {row["seconds"]:.1f} s, '
                      f'{row["dropped"]} dropped, recorder {row["recorder_cpu_pct_core"]:.1f} '
                      f'% of a core ({time.monotonic() - t_start:.0f} s)', flush=True)
            except RuntimeError as exc:
                run.failed = True
                row = {'mode': mode, 'domain_id': domain, 'error': str(exc)}
                print(f' FAILED: {exc}', flush=True)
            finally:
                procs.stop_all()
            rows.append(row)
    if run.interrupted:
        run.discard_workdir()
        return 130
    print()
    print(table(rows))
    print('\nwindow: the measured wall seconds as the sample stamps [s0, s1] the loop '
          'published in them (the recorder runs before and after); published: exact from the '
          'stamps for the stage topics, as received by a reliable watcher in this process for '
          'the controller and compensator topics; dropped: published - recorded in the window; '
          "rec gaps: the recorder's own count (recording.json, whole recording; in realtime "
          'it also counts the samples the controller never answered); CPU: utime+stime from '
          "/proc/<pid>/stat; rec % of total: recorder / (recorder + the loop's 3 processes).")
    for r in rows:
        for note in notes(r):
            print(f'[bench] note: {r["mode"]}: {note}')
    if opts.json:
        doc = {'settings': {'duration_s': opts.duration, 'storage': opts.storage,
                            'modes': modes, 'settle_s': opts.settle, 'watch': opts.watch,
                            'watch_depth': opts.watch_depth, 'tail_grace_s': opts.tail_grace,
                            'control_rate_hz': 1000.0},
               'machine': benchproc.machine(load_before),
               'results': rows}
        benchproc.write_json(opts.json, doc)
    return run.finish()


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    ap = argparse.ArgumentParser(prog='benchmark_recorder',
                                 description=__doc__.split('\n\n')[0])
    ap.add_argument('--duration', type=float, default=10.0,
                    help='measured seconds per mode (default: 10)')
    ap.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                    help='bag storage of the recorder (default: mcap)')
    ap.add_argument('--modes', default='lockstep,realtime',
                    help='clock modes, comma-separated (default: lockstep,realtime)')
    ap.add_argument('--json', metavar='FILE', help='also write the numbers to FILE')
    ap.add_argument('--settle', type=float, default=2.0,
                    help='seconds after the loop runs, and after the recorder subscribed, '
                         'before the window (default: 2)')
    ap.add_argument('--tail-grace', type=float, default=1.0,
                    help='seconds the recorder keeps running after the window, before its '
                         'SIGINT (default: 1)')
    ap.add_argument('--watch', choices=('all', 'position'), default='all',
                    help='topics the benchmark subscribes to itself: all sample topics '
                         '(exact published counts for the controller and compensator too), '
                         'or /position only (less load)')
    ap.add_argument('--watch-depth', type=int, default=10000,
                    help='history depth of the watcher subscriptions (default: 10000)')
    ap.add_argument('--domain-base', type=int, default=180,
                    help='ROS_DOMAIN_ID of the first mode (then +1 each; default: 180)')
    ap.add_argument('--startup-timeout', type=float, default=30.0,
                    help='seconds to wait for the loop to run and the recorder to subscribe')
    ap.add_argument('--stop-timeout', type=float, default=30.0,
                    help='seconds the recorder may take to close the bag after SIGINT')
    benchproc.add_workdir_options(ap, 'weights, params, bags and logs')
    opts = ap.parse_args(argv)
    if opts.duration <= 0 or opts.settle < 0 or opts.tail_grace < 0:
        ap.error('--duration must be > 0, --settle and --tail-grace >= 0')
    return driver(opts)


if __name__ == '__main__':
    sys.exit(main())
