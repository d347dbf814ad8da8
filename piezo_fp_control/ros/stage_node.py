"""``nanocube_sim``: the simulated stage (plant and both sensors) on DDS.

Clock modes (parameter ``clock_mode``, read-only):

* ``lockstep`` (default): the node publishes sample k (``/clock`` first, then ``position``,
  ``force`` and ``ground_truth/joint_states``, all stamped t_k) and advances to k+1 only when a
  ``voltage`` stamped t_k arrives. Every other node runs on ``/clock`` (``use_sim_time``). The
  run is deterministic. Until the loop answers, the current sample is re-sent every
  ``lockstep_retry_s`` (wall); once it runs, a sample left unanswered for
  ``command_timeout_s`` (wall) is stepped with ``safe_voltage_v``.
* ``realtime``: a wall-clock timer at the control rate steps the stage with the last voltage
  (zero-order hold). A command that has not answered the previous sample by the next tick is
  counted late; after ``command_timeout_s`` without any command the stage applies
  ``safe_voltage_v``.

The safe voltage defaults to the home voltage (10 V): the tip is then ~50 um off the object.
NaN or infinite voltages are dropped, counted and logged. ``~/tare_force`` (std_srvs/Trigger)
zeroes the force sensor while out of contact.
"""

from __future__ import annotations

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, Vector3Stamped, WrenchStamped
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from ..plant import Stage, StageParams
from .common import (
    declare_extra,
    DIAG_QOS,
    REALTIME_QOS,
    run_nodes,
    SAMPLE_QOS,
    SettingsBinding,
)
from .messages import stamp_ns, to_stamp

__all__ = ['NanocubeSim', 'main']

LIVE = ('object_enabled', 'object_position_m', 'force_bias_n', 'position_noise_m',
        'force_noise_n')


class NanocubeSim(Node):
    """The stage node (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__('nanocube_sim', **kwargs)
        self.clock_mode = declare_extra(self, 'clock_mode', 'lockstep',
                                        'lockstep: step on each answered sample, publish '
                                        '/clock; realtime: wall-clock timer, zero-order hold',
                                        choices=('lockstep', 'realtime'))
        self.tare_on_start = declare_extra(self, 'tare_on_start', True,
                                           'tare the force sensor before the first sample')
        self.command_timeout_s = declare_extra(
            self, 'command_timeout_s', 2.0, 'no voltage for this long (wall): apply '
            'safe_voltage_v [s]', 0.001, 3600.0, read_only=False)
        self.safe_voltage_v = declare_extra(
            self, 'safe_voltage_v', 10.0, 'voltage applied after a command timeout [V]',
            -1000.0, 1000.0, read_only=False)
        self.retry_s = declare_extra(self, 'lockstep_retry_s', 0.5,
                                     're-send an unanswered sample before the loop runs [s]',
                                     0.01, 60.0)
        self.min_subscribers = declare_extra(
            self, 'lockstep_min_subscribers', 1, 'lockstep: start only when this many '
            'subscribers (controller, recorder, monitor ...) are matched on position', 1, 1000)
        self.wait_nodes = declare_extra(
            self, 'lockstep_wait_nodes', [''], 'lockstep: start only when these nodes are up '
            '(and lockstep_grace_s later, so that their subscriptions are matched)')
        self.wait_nodes = [n for n in self.wait_nodes if n]
        self.grace_s = declare_extra(self, 'lockstep_grace_s', 0.5, 'see lockstep_wait_nodes [s]',
                                     0.0, 60.0)
        self._ready_since = None
        self.max_samples = declare_extra(self, 'max_samples', 0,
                                         'stop publishing after this many samples (0: never)',
                                         0, 2 ** 31 - 1)
        self.publish_truth = declare_extra(self, 'publish_ground_truth', True,
                                           'publish ground_truth/joint_states each sample')
        self.settings = SettingsBinding(self, StageParams, live=LIVE,
                                        on_change=self._on_settings)
        self.stage = Stage(self.settings.value)
        self.dt = self.stage.dt
        self.meas = self.stage.begin(tare=self.tare_on_start)

        self.pub_pos = self.create_publisher(PointStamped, 'position', SAMPLE_QOS)
        self.pub_force = self.create_publisher(WrenchStamped, 'force', SAMPLE_QOS)
        self.pub_truth = self.create_publisher(JointState, 'ground_truth/joint_states',
                                               SAMPLE_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', DIAG_QOS)
        self.lockstep = self.clock_mode == 'lockstep'
        self.pub_clock = (self.create_publisher(ClockMsg, '/clock', SAMPLE_QOS)
                          if self.lockstep else None)
        self.create_subscription(Vector3Stamped, 'voltage', self.on_voltage,
                                 SAMPLE_QOS if self.lockstep else REALTIME_QOS)
        self.create_service(Trigger, '~/tare_force', self.on_tare)

        self._msg_pos = PointStamped()
        self._msg_force = WrenchStamped()
        self._msg_truth = JointState(name=['x', 'hysteresis'])
        self._msg_clock = ClockMsg()
        self.counts = {'samples': 0, 'late_commands': 0, 'dropped_non_finite': 0,
                       'command_timeouts': 0, 'stale_commands': 0}
        self._lat = np.zeros(20000)          # ring buffer of command latencies [s]
        self._lat_n = 0
        self._sent_at: dict[int, float] = {}  # publish wall time of the last few samples
        self._sent_wall = 0.0
        self._running = False
        self._last_command_wall = time.monotonic()
        self._answered = True
        self._voltage = self.stage.voltage
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        if self.lockstep:
            self.create_timer(min(0.05, self.retry_s), self.on_lockstep_tick, clock=steady)
        else:
            self.create_timer(self.dt, self.on_realtime_tick, clock=steady)
        self.create_timer(1.0, self.publish_diagnostics, clock=steady)
        self.get_logger().info(f'{self.clock_mode} stage at {1 / self.dt:g} Hz, '
                               f'x0 = {self.meas.true_position_m * 1e6:.3f} um')

    # -- parameters ---------------------------------------------------------------------------
    def _on_settings(self, params: StageParams) -> None:
        self.stage.p = params

    # -- publishing -----------------------------------------------------------------------------
    def publish_sample(self) -> None:
        """Publish the current sample (clock first in lockstep)."""
        stamp = to_stamp(self.stage.t)
        m = self.meas
        if self.pub_clock is not None:
            self._msg_clock.clock = stamp
            self.pub_clock.publish(self._msg_clock)
        self._msg_pos.header.stamp = stamp
        self._msg_pos.point.x = m.position_m
        self.pub_pos.publish(self._msg_pos)
        self._msg_force.header.stamp = stamp
        self._msg_force.wrench.force.x = m.force_n
        self.pub_force.publish(self._msg_force)
        if self.publish_truth:
            tr = self._msg_truth
            tr.header.stamp = stamp
            tr.position = [m.true_position_m, m.hysteresis_m]
            tr.velocity = [m.true_velocity_m_per_s, 0.0]
            tr.effort = [m.true_force_n, 0.0]
            self.pub_truth.publish(tr)
        self._sent_wall = time.monotonic()
        self._current_ns = stamp_ns(stamp)
        self._answered = False
        sent = self._sent_at
        sent[self._current_ns] = self._sent_wall
        if len(sent) > 8:
            del sent[min(sent)]

    def _advance(self, voltage: float) -> None:
        if self.max_samples and self.counts['samples'] >= self.max_samples:
            return
        self.meas = self.stage.step(voltage)
        self.counts['samples'] += 1

    # -- lockstep -------------------------------------------------------------------------------
    def on_lockstep_tick(self) -> None:
        """Start the loop once peers are there; re-send or time out an unanswered sample."""
        now = time.monotonic()
        if not self._running:
            if not self._peers_ready(now):
                return
            if now - self._sent_wall >= self.retry_s:
                self.publish_sample()
            return
        if not self._answered and now - self._sent_wall > self.command_timeout_s:
            self.counts['command_timeouts'] += 1
            self.get_logger().warning(
                f'no voltage for sample t={self.stage.t:.3f} s within '
                f'{self.command_timeout_s:g} s: applying the safe voltage '
                f'{self.safe_voltage_v:g} V', throttle_duration_sec=5.0)
            self._advance(self.safe_voltage_v)
            self.publish_sample()

    def _peers_ready(self, now: float) -> bool:
        """Everybody the run needs is there (checked only before the loop starts)."""
        ready = (self.count_publishers('voltage') > 0
                 and self.count_subscribers('position') >= self.min_subscribers)
        if ready and self.wait_nodes:
            present = {n for n, _ in self.get_node_names_and_namespaces()}
            ready = all(n in present for n in self.wait_nodes)
        if not ready:
            self._ready_since = None
            return False
        if self._ready_since is None:
            self._ready_since = now
        return now - self._ready_since >= (self.grace_s if self.wait_nodes else 0.0)

    # -- realtime -------------------------------------------------------------------------------
    def on_realtime_tick(self) -> None:
        """Zero-order hold: step with the last voltage, publish the new sample."""
        if not self.context.ok():
            return
        if not self._answered and self.counts['samples'] > 0:
            self.counts['late_commands'] += 1
        voltage = self._voltage
        if time.monotonic() - self._last_command_wall > self.command_timeout_s:
            if voltage != self.safe_voltage_v:
                self.counts['command_timeouts'] += 1
                self.get_logger().warning(f'no voltage for {self.command_timeout_s:g} s: '
                                          f'applying the safe voltage {self.safe_voltage_v:g} V',
                                          throttle_duration_sec=5.0)
            voltage = self._voltage = self.safe_voltage_v
        self._advance(voltage)
        self.publish_sample()

    # -- commands -------------------------------------------------------------------------------
    def on_voltage(self, msg: Vector3Stamped) -> None:
        """A voltage answering a sample."""
        v = msg.vector.x
        if not math.isfinite(v):
            self.counts['dropped_non_finite'] += 1
            self.get_logger().error(f'dropped a non-finite voltage ({v})',
                                    throttle_duration_sec=2.0)
            return
        ns = stamp_ns(msg.header.stamp)
        now = time.monotonic()
        sent = self._sent_at.pop(ns, None)
        if sent is not None:                     # late answers count in the latency too
            self._lat[self._lat_n % self._lat.size] = now - sent
            self._lat_n += 1
        if self._answered or ns != self._current_ns:
            self.counts['stale_commands'] += 1
            return
        self._answered = True
        self._last_command_wall = now
        if self.lockstep:
            self._running = True
            self._advance(v)
            if not (self.max_samples and self.counts['samples'] >= self.max_samples):
                self.publish_sample()
        else:
            self._voltage = v

    def on_tare(self, request, response):
        """std_srvs/Trigger: zero the force sensor (refused in contact)."""
        try:
            offset = self.stage.tare_force()
        except ValueError as exc:
            response.success, response.message = False, str(exc)
            return response
        response.success = True
        response.message = f'tared: offset {offset * 1e3:.3f} mN'
        self.get_logger().info(response.message)
        return response

    def publish_diagnostics(self) -> None:
        """Counts, and in realtime the command latency."""
        status = DiagnosticStatus(name='nanocube_sim: loop', hardware_id='nanocube_sim')
        late = self.counts['late_commands'] + self.counts['command_timeouts']
        status.level = DiagnosticStatus.WARN if late else DiagnosticStatus.OK
        status.message = f'{self.clock_mode}: {self.counts["samples"]} samples, {late} late'
        values = dict(self.counts)
        values['sim_time_s'] = f'{self.stage.t:.3f}'
        values['force_offset_n'] = f'{self.stage.force_offset_n:.6f}'
        n = min(self._lat_n, self._lat.size)
        if n:
            i50, i99 = n // 2, int(0.99 * (n - 1))
            part = np.partition(self._lat[:n], (i50, i99))   # O(n), off the hot path
            values['latency_p50_s'] = f'{part[i50]:.6f}'
            values['latency_p99_s'] = f'{part[i99]:.6f}'
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = to_stamp(self.stage.t) if self.lockstep else \
            self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)


def main(args=None) -> int:
    """Entry point of ``nanocube_sim``."""
    return run_nodes('nanocube_sim', [NanocubeSim], args)
