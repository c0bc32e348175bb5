
from setuptools import find_packages, setup

package_name = "wayvla_planner_node"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="wayvla developers",
    maintainer_email="dev@wayvla.invalid",
    description="Planner node: decodes waypoint plans (Block-AR / Token-AR) on request and publishes them.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'planner = wayvla_planner_node.node:main'
        ],
    },
)
