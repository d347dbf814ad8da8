"""Safety basics on DDS: non-finite inputs dropped and counted, stale inputs reported,
namespaces for a second stage."""

from __future__ import annotations

import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, Vector3Stamped, WrenchStamped
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rosutil import params, Procs, ros_env

from piezo_fp_control.ros.common import SAMPLE_QOS


@pytest.fixture
def peer():
    env = ros_env()
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(env['ROS_DOMAIN_ID']))
    node = rclpy.create_node('test_peer', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    with Procs(env) as procs:
        yield node, ex, procs
    ex.shutdown()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def spin_until(ex, cond, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
        if cond():
            return True
    return False


def diag_value(msgs, name, key):
    for arr in reversed(msgs):
        for st in arr.status:
            if st.name == name:
                for kv in st.values:
                    if kv.key == key:
                        return kv.value
    return None


def test_stage_drops_a_nan_voltage_and_steps_on_a_valid_one(peer):
    node, ex, procs = peer
    samples, diags = [], []
    node.create_subscription(PointStamped, 'position', samples.append, SAMPLE_QOS)
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    pub = node.create_publisher(Vector3Stamped, 'voltage', SAMPLE_QOS)
    procs.start('nanocube_sim', '--ros-args', *params('nanocube_sim.yaml'))
    assert spin_until(ex, lambda: samples and pub.get_subscription_count())
    bad = Vector3Stamped()
    bad.header.frame_id = 'test#1'                  # the stage obeys one named source
    bad.header.stamp = samples[0].header.stamp
    bad.vector.x = float('nan')
    pub.publish(bad)
    assert spin_until(ex, lambda: diag_value(diags, 'nanocube_sim: loop',
                                             'dropped_non_finite') == '1')
    stamps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in samples}
    assert stamps == {(0, 0)}                       # still waiting on sample 0
    good = Vector3Stamped()
    good.header.frame_id = 'test#1'
    good.header.stamp = samples[0].header.stamp
    good.vector.x = 10.0
    pub.publish(good)
    assert spin_until(ex, lambda: any(m.header.stamp.nanosec == 1_000_000 for m in samples))


def test_controller_drops_nan_and_reports_stale_inputs(peer, tmp_path):
    node, ex, procs = peer
    diags = []
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    pos = node.create_publisher(PointStamped, 'position', SAMPLE_QOS)
    force = node.create_publisher(WrenchStamped, 'force', SAMPLE_QOS)
    rt = tmp_path / 'rt.yaml'
    rt.write_text('fp_controller:\n  ros__parameters:\n    clock_mode: realtime\n')
    procs.start('fp_controller', '--ros-args', *params('fp_controller.yaml', str(rt)))
    assert spin_until(ex, lambda: pos.get_subscription_count() and force.get_subscription_count())
    p, f = PointStamped(), WrenchStamped()
    p.point.x = float('nan')
    pos.publish(p)                                  # realtime inputs keep only the newest
    assert spin_until(ex, lambda: diag_value(       # sample: this one is taken first
        diags, 'fp_controller', 'dropped_non_finite') == '1')
    p.point.x, f.wrench.force.x = 110e-6, 0.0
    p.header.stamp.nanosec = f.header.stamp.nanosec = 1_000_000
    pos.publish(p)
    force.publish(f)
    assert spin_until(ex, lambda: diag_value(diags, 'fp_controller', 'stale_holds') == '1')
    assert diag_value(diags, 'fp_controller', 'dropped_non_finite') == '1'
    levels = [st.level for arr in diags for st in arr.status if st.name == 'fp_controller']
    assert levels[-1] == DiagnosticStatus.ERROR       # while stale


def test_a_second_stage_in_its_own_namespace(peer):
    node, ex, procs = peer
    procs.start('nanocube_sim', '--ros-args', '-r', '__ns:=/stage2',
                *params('nanocube_sim.yaml'))

    def names():
        return {n for n, _ in node.get_topic_names_and_types()}
    assert spin_until(ex, lambda: {'/stage2/position', '/stage2/force',
                                   '/stage2/ground_truth/joint_states'} <= names())
    assert spin_until(ex, lambda: '/stage2/nanocube_sim/tare_force' in
                      {n for n, _ in node.get_service_names_and_types()})


def test_stage_applies_the_safe_voltage_after_a_command_timeout(peer, tmp_path):
    node, ex, procs = peer
    samples, diags, truth = [], [], []
    from sensor_msgs.msg import JointState
    node.create_subscription(PointStamped, 'position', samples.append, SAMPLE_QOS)
    node.create_subscription(JointState, 'ground_truth/joint_states', truth.append, SAMPLE_QOS)
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    pub = node.create_publisher(Vector3Stamped, 'voltage', SAMPLE_QOS)
    fast = tmp_path / 'fast.yaml'
    fast.write_text('nanocube_sim:\n  ros__parameters:\n    command_timeout_s: 0.2\n'
                    '    safe_voltage_v: -20.0\n')
    procs.start('nanocube_sim', '--ros-args', *params('nanocube_sim.yaml', str(fast)))
    assert spin_until(ex, lambda: samples and pub.get_subscription_count())
    v = Vector3Stamped()
    v.header.frame_id = 'test#1'
    v.header.stamp = samples[0].header.stamp
    v.vector.x = 10.0
    pub.publish(v)                                  # the loop runs; then nobody answers
    assert spin_until(ex, lambda: diag_value(diags, 'nanocube_sim: loop',
                                             'command_timeouts') not in (None, '0'))
    assert spin_until(ex, lambda: len(truth) >= 3)
    # at -20 V the stage retracts: the true position falls after the timeouts
    assert truth[-1].position[0] < truth[0].position[0] - 1e-6


SEQUENCER = """
import sys
import rclpy
from std_msgs.msg import Header
from piezo_fp_control.ros.common import PHASE_QOS
rclpy.init()
node = rclpy.create_node('cell_task')
pub = node.create_publisher(Header, 'phase', PHASE_QOS)
pub.publish(Header(frame_id=sys.argv[1]))
print('publishing', flush=True)
rclpy.spin(node)
"""


def test_a_killed_sequencer_in_the_hold_makes_the_controller_end_the_cycle(peer):
    import signal
    import subprocess
    import sys

    from std_msgs.msg import Header

    from piezo_fp_control.ros.common import LATCHED_QOS, SEQUENCER_LEASE_S
    node, ex, procs = peer
    diags, outcomes = [], []
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    node.create_subscription(Header, 'outcome', outcomes.append, LATCHED_QOS)
    procs.start('fp_controller', '--ros-args', *params('fp_controller.yaml'))
    task = subprocess.Popen([sys.executable, '-c', SEQUENCER, 'hold'], env=procs.env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert spin_until(ex, lambda: diag_value(diags, 'fp_controller', 'phase') == 'hold')
        assert not outcomes                       # alive: the controller leaves the cycle be
        t_kill = time.monotonic()
        task.send_signal(signal.SIGKILL)
        assert spin_until(ex, lambda: outcomes, timeout=30.0)
        waited = time.monotonic() - t_kill
    finally:
        task.kill()
        task.wait()
    words = outcomes[0].frame_id
    assert words.startswith('aborted: lost a loop member: sequencer lost'), words
    assert 'the controller retracted' in words
    # the lease plus the grace (lockstep's), with room for a loaded host: a bound, not a
    # timing measurement
    from piezo_fp_control.ros.controller_node import SEQUENCER_GRACE_LOCKSTEP_S
    assert waited < SEQUENCER_LEASE_S + SEQUENCER_GRACE_LOCKSTEP_S + 5.0, waited
