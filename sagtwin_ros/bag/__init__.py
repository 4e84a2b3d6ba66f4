"""ROS 2 bags as single MCAP files: schemas, writing, recovery of unfinished files, summaries.

ROS-free (no rclpy import): the recorder node (:mod:`sagtwin_ros.nodes.recorder`) feeds
:class:`~sagtwin_ros.bag.writer.BagWriter` with the serialized bytes of its raw subscriptions.

- :mod:`~sagtwin_ros.bag.schema`: ``ros2msg`` schema text and RIHS01 hashes from installed ``.msg``
  files.
- :mod:`~sagtwin_ros.bag.writer`: :class:`BagWriter`, :func:`default_bag_name`; path policy
  ``x.mcap.active`` while recording, ``x.mcap`` once finished.
- :mod:`~sagtwin_ros.bag.recover`: :func:`recover` an unfinished/truncated MCAP.
- :mod:`~sagtwin_ros.bag.info`: :func:`bag_info` / :func:`info_text` summaries.
"""

from sagtwin_ros.bag.info import bag_info, info_text
from sagtwin_ros.bag.recover import recover
from sagtwin_ros.bag.schema import message_definition, type_hash
from sagtwin_ros.bag.writer import BagWriter, default_bag_name

__all__ = [
    "BagWriter",
    "bag_info",
    "default_bag_name",
    "info_text",
    "message_definition",
    "recover",
    "type_hash",
]
