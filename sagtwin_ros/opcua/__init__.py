"""OPC UA for the twin: a DCS bridge client and a DCS simulator, both built on asyncua.

- :mod:`~sagtwin_ros.opcua.tag_map`: the YAML tag map (NodeId -> message field, units, direction);
- :mod:`~sagtwin_ros.opcua.certs`: self-signed application certificates for server and client;
- :mod:`~sagtwin_ros.opcua.client`: the ROS-free bridge client on its own asyncio thread
  (security, subscriptions/polling, reconnect, guarded writes);
- :mod:`~sagtwin_ros.opcua.samples`: the quality of a reading and the assembly of samples;
- :mod:`~sagtwin_ros.opcua.server`: the DCS simulator (``sagtwin dcs-sim``) serving the
  simulated mill as tags.

The ROS node that wraps the client is :mod:`sagtwin_ros.nodes.dcs_bridge`. Nothing in this
package imports rclpy.
"""
