"""piezo_fp_control: smooth force-position switching control of a piezo micropositioning stage.

The modules of this package (hysteresis, plant, control, supervisor, trajectory, task,
metrics, simulation) form a pure core that never imports rclpy; the ROS 2 nodes wrap it.
"""

__version__ = '0.1.0'
