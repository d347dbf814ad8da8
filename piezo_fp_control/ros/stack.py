r"""``fp_stack``: several of the stage's nodes in one process, on one executor.

The same node classes as the separate executables; only the process boundary goes, which
saves the cross-process hops of the loop (for users who need a fast real-time loop)::

    fp_stack --nodes nanocube_sim,pi_compensator,fp_controller,cell_task \\
        --ros-args --params-file config/common.yaml ...
"""

from __future__ import annotations

import argparse
import sys

from .common import run_nodes

__all__ = ['main', 'NODE_CLASSES']


def _classes():
    from .compensator_node import PiCompensator
    from .controller_node import FpController
    from .monitor_node import RunMonitor
    from .stage_node import NanocubeSim
    from .task_node import CellTaskNode
    return {'nanocube_sim': NanocubeSim, 'pi_compensator': PiCompensator,
            'fp_controller': FpController, 'cell_task': CellTaskNode,
            'run_monitor': RunMonitor}


NODE_CLASSES = ('nanocube_sim', 'pi_compensator', 'fp_controller', 'cell_task', 'run_monitor')


def main(args=None) -> int:
    """Entry point of ``fp_stack``."""
    argv = list(sys.argv if args is None else args)
    ros_at = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    ap = argparse.ArgumentParser(prog='fp_stack', description=__doc__.split('\n\n')[0])
    ap.add_argument('--nodes', default='nanocube_sim,pi_compensator,fp_controller,cell_task',
                    help='comma-separated node names, from: ' + ', '.join(NODE_CLASSES))
    ap.add_argument('--executor', choices=('events', 'single'), default='events',
                    help='rclpy executor (default: the EventsExecutor)')
    opts = ap.parse_args(argv[1:ros_at])
    classes = _classes()
    names = [n.strip() for n in opts.nodes.split(',') if n.strip()]
    unknown = [n for n in names if n not in classes]
    if unknown or not names:
        print(f'fp_stack: error: unknown node(s) {", ".join(unknown) or "(none)"}',
              file=sys.stderr)
        return 2
    return run_nodes('fp_stack', [classes[n] for n in names], [argv[0]] + argv[ros_at:],
                     executor=opts.executor)
