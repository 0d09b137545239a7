"""Names shared by the simulator, the dataset and the policies (the task's public contract)."""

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

# Task phase, as recorded in the `/task` topic (`phase` field) and in EnvState.task.phase.
PHASES = (
    "reach",  # 0: not yet grasped
    "screw",  # 1: handle grasped
    "retract",  # 2: released after grasping, on the way to the end-zone
    "rest",  # 3: hand resting in the end-zone
    "done",  # 4: rested for rest_steps; episode over
)
PHASE_INDEX = {p: i for i, p in enumerate(PHASES)}
