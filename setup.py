"""ament_python package definition of sagtwin_ros (works with colcon and with pip)."""

from glob import glob

from setuptools import find_packages, setup

package_name = "sagtwin_ros"
PLANT_DIRS = sorted(glob("config/plants/*"))

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["tests", "tests.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", sorted(glob("config/*.yaml") + glob("config/*.json"))),
        # the simulated plants: config/plants/<name>/{plant,export,expert}.yaml
        *[("share/" + package_name + "/" + d, sorted(glob(d + "/*.yaml"))) for d in PLANT_DIRS],
        ("share/" + package_name + "/launch", sorted(glob("launch/*"))),
    ],
    # the HTML report's chart library (uPlot, MIT, vendored: the report must open without a network)
    package_data={package_name: ["report_assets/*"]},
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="sagtwin_ros maintainers",
    maintainer_email="sagtwin@example.com",
    description="Digital twin of an expert-controlled SAG mill as a ROS 2 node graph",
    license="Apache-2.0",
    python_requires=">=3.11",
    entry_points={
        "console_scripts": [
            "sagtwin = sagtwin_ros.cli:main",
            # the nodes of the graph (ros2 run sagtwin_ros <name>)
            "expert = sagtwin_ros.nodes.entry:expert",
            "regulatory = sagtwin_ros.nodes.entry:regulatory",
            "narx_plant = sagtwin_ros.nodes.entry:narx_plant",
            "expert_simulation = sagtwin_ros.nodes.entry:expert_simulation",
            "regulatory_simulation = sagtwin_ros.nodes.entry:regulatory_simulation",
            "narx_plant_simulation = sagtwin_ros.nodes.entry:narx_plant_simulation",
            "detector = sagtwin_ros.nodes.entry:detector",
            "process = sagtwin_ros.nodes.entry:process",
            "recorder = sagtwin_ros.nodes.entry:recorder",
            "dcs_bridge = sagtwin_ros.nodes.entry:dcs_bridge",
            "supervisor = sagtwin_ros.nodes.entry:supervisor",
        ],
    },
)
