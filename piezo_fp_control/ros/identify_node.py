"""``pi_identify``: identifies the PI hysteresis model on the running ``nanocube_sim``.

Answers each ``position`` sample with the next voltage of the identification sequence (the
core's: a descent to v_min, then the decaying sinusoid), records the measured response, fits
the modified PI model with the core's code, prints the fit figures and writes a params YAML
(``output_file``) that ``pi_compensator`` loads. Run the stage without the object
(``object_enabled:=false``): the sample is mounted after identification.
"""

from __future__ import annotations

import json
import os
import sys

from geometry_msgs.msg import PointStamped, Vector3Stamped
import numpy as np
from rclpy.node import Node

from ..errors import IdentificationError
from ..hysteresis import save_weights
from ..plant import StageParams
from ..simulation import fit_identification, identification_sequence, IdentifyParams
from .common import declare_extra, run_nodes, SAMPLE_QOS, SettingsBinding
from .messages import stamp_ns

__all__ = ['PiIdentify', 'main']


class PiIdentify(Node):
    """The identification node (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__('pi_identify', **kwargs)
        self.settings = SettingsBinding(self, IdentifyParams, live=())
        self.output_file = declare_extra(self, 'output_file', 'pi_weights.yaml',
                                         'params YAML to write the weights to')
        self.v_home = declare_extra(self, 'v_home_v', 10.0, 'home voltage of the stage [V]',
                                    -1000.0, 1000.0)
        p = self.settings.value
        sp = StageParams(v_home_v=self.v_home, v_min_v=p.v_min_v, v_max_v=p.v_max_v,
                         control_rate_hz=p.control_rate_hz)
        self.seq, self.first = identification_sequence(sp, p)
        self.y = np.full(self.seq.size, np.nan)
        self.k = 0
        self.pub = self.create_publisher(Vector3Stamped, 'voltage', SAMPLE_QOS)
        self.create_subscription(PointStamped, 'position', self.on_position, SAMPLE_QOS)
        self._msg = Vector3Stamped()
        self._last_ns = None
        self.done = False
        self.exit_code = 0
        self.bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=self.seq.size, desc='identification', unit='sample',
                            leave=False)
        self.get_logger().info(f'identification: {self.seq.size} samples '
                               f'({self.seq.size * (1 / p.control_rate_hz):.1f} s of stage time)')

    def on_position(self, msg: PointStamped) -> None:
        """Record the response to the previous voltage, send the next one."""
        ns = stamp_ns(msg.header.stamp)
        if ns == self._last_ns:                    # re-sent sample: answer again
            self._msg.header.stamp = msg.header.stamp
            self.pub.publish(self._msg)
            return
        self._last_ns = ns
        if self.k > 0:
            self.y[self.k - 1] = msg.point.x
        if self.k >= self.seq.size:
            self.finish()
            return
        self._msg.header.stamp = msg.header.stamp
        self._msg.vector.x = float(self.seq[self.k])
        self.pub.publish(self._msg)
        self.k += 1
        if self.bar is not None and self.k % 100 == 0:
            self.bar.update(100)

    def finish(self) -> None:
        """Fit, print, write."""
        if self.bar is not None:
            self.bar.close()
        try:
            result = fit_identification(self.seq, self.y, self.first, self.settings.value)
        except IdentificationError as exc:
            self.get_logger().error(f'identification failed: {exc}')
            self.exit_code, self.done = 1, True
            return
        d = os.path.dirname(os.path.abspath(self.output_file))
        os.makedirs(d, exist_ok=True)
        save_weights(self.output_file, result.model)
        figures = {'pi_fit_rms_pct': result.rms_pct, 'pi_fit_max_pct': result.max_pct,
                   'pi_fit_classical_rms_pct': result.classical_rms_pct,
                   'span_m': result.span_m, 'samples': result.n_samples}
        with open(os.path.splitext(self.output_file)[0] + '_fit.json', 'w',
                  encoding='utf-8') as handle:
            json.dump(figures, handle, indent=2)
        np.savez(os.path.splitext(self.output_file)[0] + '_data.npz', voltage_v=self.seq,
                 position_m=self.y)
        print(f'PI identification: fit RMS {result.rms_pct:.3f} %, max {result.max_pct:.3f} % '
              f'of span ({result.span_m * 1e6:.1f} um); classical PI alone: RMS '
              f'{result.classical_rms_pct:.3f} %; weights -> {self.output_file}', flush=True)
        self.done = True


def main(args=None) -> int:
    """Entry point of ``pi_identify``."""
    return run_nodes('pi_identify', [PiIdentify], args)
