from glob import glob

from setuptools import find_packages, setup

package_name = "wayvla_sim_bridge"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        (f'share/{package_name}/assets', glob('assets/*')),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="wayvla developers",
    maintainer_email="dev@wayvla.invalid",
    description="MuJoCo emulation of the dual AR5-5 robot: MJCF, tasks with success checks, scripted demonstrations, and the bridge node.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'sim_bridge = wayvla_sim_bridge.node:main',
            'wayvla-sim-demos = wayvla_sim_bridge.demos:main',
            'wayvla-sim-layouts = wayvla_sim_bridge.layouts:main',
            'wayvla-eval = wayvla_sim_bridge.evaluate:main',
            'wayvla-faithfulness = wayvla_sim_bridge.faithfulness:main',
            'wayvla-plan-accuracy = wayvla_sim_bridge.plan_accuracy:main'
        ],
    },
)
