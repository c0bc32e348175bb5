
from setuptools import find_packages, setup

package_name = "wayvla_telemetry"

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
    description="Bag recorder and player nodes, telemetry report and timeline plots.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'recorder = wayvla_telemetry.recorder:main',
            'player = wayvla_telemetry.player:main',
            'wayvla-telemetry = wayvla_telemetry.cli:main'
        ],
    },
)
