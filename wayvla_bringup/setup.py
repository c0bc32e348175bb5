from setuptools import find_packages, setup

package_name = "wayvla_bringup"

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
    description="Bringup compositions: the co-located runner (planner and executor nodes in one process sharing one model).",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'colocated = wayvla_bringup.colocated:main',
        ],
    },
)
