"""Names of the simulated robot shared by every task, the dataset and the policies."""

# The 7 actuated joints, in action / proprioception order: 6 arm joints, then the hand.
JOINT_NAMES = (
    "shoulder_yaw",
    "shoulder_pitch",
    "upper_arm_roll",
    "elbow",
    "wrist_pitch",
    "wrist_roll",
    "hand",
)
NUM_JOINTS = len(JOINT_NAMES)
JOINT_UNITS = ("rad",) * 6 + ("m",)  # the hand is a slide joint (0 open .. 0.025 closed)

CAMERA_NAMES = ("head", "wrist")
