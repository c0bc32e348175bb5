from setuptools import find_packages, setup

package_name = "wayvla_core"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    # the bundled default checkpoint (make policy) ships inside the package
    package_data={"wayvla_core": ["checkpoints/default/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["numpy", "torch", "safetensors", "pyyaml", "tqdm", "matplotlib", "rosbags", "opencv-python-headless"],
    zip_safe=True,
    maintainer="wayvla developers",
    maintainer_email="dev@wayvla.invalid",
    description="ROS-free core of wayvla: robot profiles, waypoint extraction, tokenizer, models, decoders, flow matching, NGM, training, metrics, checkpoint I/O.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'wayvla-waypoints = wayvla_core.waypoints_cli:main',
            'wayvla-train = wayvla_core.train:main',
            'wayvla-average = wayvla_core.average:main'
        ],
    },
)
