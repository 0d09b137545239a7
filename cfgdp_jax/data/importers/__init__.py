"""Importers of recordings made outside the project (a robot's ROS 2 bags, a LeRobot dataset)
into the project's episode files (docs/data.md), and the `cfgdp import` command.

    mapping.py   the mapping file (TOML or JSON): which topic / feature is which camera, the
                 joint state, the commanded action and the joint order
    resample.py  streams at their own rates -> one row per control step, by timestamp
    rosbag2.py   rosbag2 directories (MCAP or sqlite3 storage, CDR) read with `rosbags`
    lerobot.py   LeRobot dataset directories (v3, v2.1) read with pyarrow + PyAV
    command.py   `cfgdp import`: writes episode_NNNN.mcap + dataset.json
See docs/data.md, "Bringing your own robot's data".
"""
