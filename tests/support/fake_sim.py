"""Test-only robot: integrates /wayvla/joint_command into /joint_states (100 Hz) and publishes small camera
images (10 Hz) and the instruction (latched). `~/publish` (SetBool) stops/starts the joint states.

Run: python tests/support/fake_sim.py [--static]  (a real process, so node tests talk to it over DDS);
--static keeps the robot where it is (commands are received, not followed).
"""

from __future__ import annotations

import sys

import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String
from std_srvs.srv import SetBool

from wayvla_core.profiles import get_profile
from wayvla_ros.convert import image_msg, joint_positions, joint_state_msg
from wayvla_ros.qos import LATCHED, RELIABLE, SENSOR
from wayvla_ros.run import main_for

PROFILE = get_profile("dual_arm")


class FakeSim(Node):
    def __init__(self) -> None:
        super().__init__("fake_sim")
        self.follow = "--static" not in sys.argv
        self.q = np.concatenate([np.zeros(PROFILE.n_config), np.full(PROFILE.n_gripper, 0.085)])
        self.target = self.q.copy()
        self.publishing = True
        self.js_pub = self.create_publisher(JointState, "/joint_states", SENSOR)
        self.cams = {c: self.create_publisher(Image, f"/camera/{c}/image_raw", SENSOR)
                     for c in ("external", "left_wrist", "right_wrist")}
        self.instr_pub = self.create_publisher(String, "/wayvla/instruction", LATCHED)
        self.instr_pub.publish(String(data="put the pepper in the box"))
        self.create_subscription(JointState, "/wayvla/joint_command", self._on_cmd, RELIABLE)
        self.create_service(SetBool, "~/publish", self._on_publish)
        self.create_timer(0.01, self._step)
        self.create_timer(0.1, self._images)

    def _on_cmd(self, msg: JointState) -> None:
        self.target = joint_positions(msg, PROFILE.joint_names)

    def _on_publish(self, req: SetBool.Request, res: SetBool.Response) -> SetBool.Response:
        self.publishing = bool(req.data)
        res.success = True
        return res

    def _step(self) -> None:
        if self.follow:
            self.q += 0.6 * (self.target - self.q)  # a stiff position servo
        if self.publishing:
            self.js_pub.publish(joint_state_msg(PROFILE.joint_names, self.q,
                                                stamp=self.get_clock().now().nanoseconds * 1e-9))

    def _images(self) -> None:
        img = np.full((16, 16, 3), 128, dtype=np.uint8)
        img[..., 0] = np.uint8(int(100 * (1 + np.tanh(self.q[0]))))
        for pub in self.cams.values():
            pub.publish(image_msg(img, stamp=self.get_clock().now().nanoseconds * 1e-9))


if __name__ == "__main__":
    main_for(FakeSim)
