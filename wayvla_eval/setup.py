from setuptools import find_packages, setup

package_name = "wayvla_eval"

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
    description="ROS-free evaluation in simulation: closed-loop success, the faithfulness study (S, B, U), plan accuracy.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            'wayvla-eval = wayvla_eval.evaluate:main',
            'wayvla-faithfulness = wayvla_eval.faithfulness:main',
            'wayvla-plan-accuracy = wayvla_eval.plan_accuracy:main',
            'wayvla-vision-probe = wayvla_eval.vision_probe:main',
        ],
    },
)
