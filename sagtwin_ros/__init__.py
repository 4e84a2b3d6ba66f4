"""sagtwin_ros: digital twin of an expert-controlled SAG mill, as a ROS 2 node graph.

The algorithms live in ROS-free modules (``sagtwin_ros.expert``, ``sagtwin_ros.plant``,
``sagtwin_ros.historian``, ``sagtwin_ros.prepare``); ROS nodes are thin shells over them.
"""

__version__ = "0.1.0"
