from setuptools import find_packages, setup

package_name = "wayvla_sim"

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
    description="ROS-free MuJoCo emulation of the dual AR5-5 robot: MJCF model, tasks with success checks, scripted experts, kinematics, real-time stepping, bag I/O, the rollout runner, demo and layout generation.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'wayvla-sim-demos = wayvla_sim.demos:main',
            'wayvla-sim-layouts = wayvla_sim.layouts:main',
        ],
    },
)
