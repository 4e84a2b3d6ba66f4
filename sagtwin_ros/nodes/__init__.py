"""ROS 2 nodes of the twin graph: thin rclpy shells over the ROS-free core modules.

Each node is a module ``sagtwin_ros.nodes.<exec>`` with one node class (its ``__init__`` takes the
keyword arguments of :class:`rclpy.node.Node`, so the launcher can compose nodes in one process)
and a ``main(args=None) -> int`` console entry point of the same name as the executable. The twin's
three models have two node classes each, over the same core: beside a measured process (``expert``,
``regulatory``, ``narx_plant``) and in a simulation run of the twin alone (``*_simulation``, under
the same node names, so the topics are the same).
"""

from __future__ import annotations

#: executable name -> "module:Class" of every node (used by ``sagtwin launch --composed``)
NODES: dict[str, str] = {
    "expert": "sagtwin_ros.nodes.expert:ExpertNode",
    "regulatory": "sagtwin_ros.nodes.regulatory:RegulatoryNode",
    "narx_plant": "sagtwin_ros.nodes.narx_plant:NarxPlantNode",
    "expert_simulation": "sagtwin_ros.nodes.expert_simulation:ExpertSimulationNode",
    "regulatory_simulation": "sagtwin_ros.nodes.regulatory_simulation:RegulatorySimulationNode",
    "narx_plant_simulation": "sagtwin_ros.nodes.narx_plant_simulation:NarxPlantSimulationNode",
    "detector": "sagtwin_ros.nodes.detector:DetectorNode",
    "process": "sagtwin_ros.nodes.process:ProcessNode",
    "recorder": "sagtwin_ros.nodes.recorder:RecorderNode",
    "dcs_bridge": "sagtwin_ros.nodes.dcs_bridge:DcsBridgeNode",
    "supervisor": "sagtwin_ros.nodes.supervisor:SupervisorNode",
}

#: executables whose nodes are managed (lifecycle) nodes (:mod:`sagtwin_ros.nodes.managed`): the
#: launcher sets their ``autostart`` to false and brings them up through their transitions
MANAGED: frozenset[str] = frozenset(
    {
        "expert",
        "regulatory",
        "narx_plant",
        "detector",
        "supervisor",
        "process",
        "expert_simulation",
        "regulatory_simulation",
        "narx_plant_simulation",
    }
)
