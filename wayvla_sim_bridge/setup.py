from setuptools import find_packages, setup

package_name = "wayvla_sim_bridge"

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
    description="The sim bridge node: the MuJoCo emulation of the dual AR5-5 robot (wayvla_sim) on ROS topics and services.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'sim_bridge = wayvla_sim_bridge.node:main',
        ],
    },
)
