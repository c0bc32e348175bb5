
from setuptools import find_packages, setup

package_name = "wayvla_executor_node"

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
    description="Executor node: 30 Hz control loop running the NGM flow-matching expert with ruckig smoothing and receding-horizon replanning.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'executor = wayvla_executor_node.node:main',
        ],
    },
)
