"""Presentation rendering: a third-person view of recorded states, for films (not for policies).

    pr = PresentRenderer(sim_cfg, height=360, width=640)
    frames = pr.render(qpos [T, 7], mocap_pos [T, 3, 3], mocap_quat [T, 3, 4])   # uint8 [T, H, W, 3]

The presentation model is a SEPARATE MjModel compiled from the task's MJCF (Task.build_mjcf)
with, added only here: a world camera `present` (three-quarter view from the front-left of
the table, the robot, the workpiece and the end-zone in frame), an offscreen buffer of the
presentation size, 4x multisampling, 2048 px shadow maps and the key light casting shadows.
The task model, its `head` / `wrist` cameras and what the policy sees are untouched (the task
MJCF is not edited; tests check the head / wrist renders bit for bit). The bodies, joints and
mocap bodies are the same, so a recorded qpos + mocap pose sets the scene exactly; per frame
only mj_kinematics + mj_camlight run (no simulation), one reused MjData and Renderer.
"""

from __future__ import annotations


import numpy as np

from cfgdp_jax import tasks
from cfgdp_jax.sim import robot, spec

PRESENT_CAMERA = "present"
# third-person camera: in front of the robot, to its right-hand side, above the table
PRESENT_CAM_POS = (0.98, -0.62, 1.34)
PRESENT_CAM_TARGET = (0.22, -0.22, 1.02)
PRESENT_FOVY = 52
PRESENT_CAMERAS = (PRESENT_CAMERA,) + spec.CAMERA_NAMES  # what PresentRenderer can render


def _replace_once(xml: str, old: str, new: str) -> str:
    if xml.count(old) != 1:
        raise ValueError(f"present: the task MJCF must contain {old!r} exactly once "
                         f"(found {xml.count(old)}); update present.py with the task's scene")
    return xml.replace(old, new)


def build_present_mjcf(sim_cfg, height: int = 360, width: int = 640, *, shadows: bool = True,
                       samples: int = 4) -> str:
    """The task's MJCF plus the presentation camera, buffer size, multisampling and shadows."""
    xml = tasks.of(sim_cfg).build_mjcf(sim_cfg)
    offw, offh = max(320, sim_cfg.image_width), max(240, sim_cfg.image_height)
    xml = _replace_once(xml, f'<global offwidth="{offw}" offheight="{offh}"/>',
                        f'<global offwidth="{max(offw, int(width))}" offheight="{max(offh, int(height))}"/>')
    xml = _replace_once(xml, '<quality shadowsize="0" offsamples="0"',
                        f'<quality shadowsize="{1024 if shadows else 0}" offsamples="{int(samples)}"')
    if shadows:
        xml = _replace_once(xml, '<light name="key" directional="true" castshadow="false"',
                            '<light name="key" directional="true" castshadow="true"')
    axes = robot.xyaxes_look(PRESENT_CAM_POS, PRESENT_CAM_TARGET)
    cam = (f'    <camera name="{PRESENT_CAMERA}" pos="{robot.fmt(PRESENT_CAM_POS)}" '
           f'xyaxes="{axes}" fovy="{PRESENT_FOVY}"/>\n  </worldbody>')
    return _replace_once(xml, "  </worldbody>", cam)


class PresentRenderer:
    """Renders recorded states of the task with the presentation model (uint8 RGB)."""

    def __init__(self, sim_cfg, height: int = 360, width: int = 640, *, shadows: bool = True,
                 samples: int = 4):
        import mujoco

        if int(height) < 16 or int(width) < 16:
            raise ValueError(f"present: size {width}x{height} is too small")
        self.height, self.width = int(height), int(width)
        self.model = mujoco.MjModel.from_xml_string(
            build_present_mjcf(sim_cfg, self.height, self.width, shadows=shadows, samples=samples))
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, self.height, self.width)
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(bool(shadows))
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        self.opt = mujoco.MjvOption()
        self.cams = {c: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in PRESENT_CAMERAS}

    def render_one(self, qpos, mocap_pos, mocap_quat, camera: str = PRESENT_CAMERA,
                   out: np.ndarray | None = None) -> np.ndarray:
        """One frame [H, W, 3] of the state (qpos [nq], mocap_pos [nmocap, 3], mocap_quat [nmocap, 4])."""
        import mujoco

        if camera not in self.cams:
            raise ValueError(f"present: camera {camera!r} not one of {', '.join(PRESENT_CAMERAS)}")
        m, d = self.model, self.data
        d.qpos[:] = np.asarray(qpos, np.float64)
        d.mocap_pos[:] = np.asarray(mocap_pos, np.float64)
        d.mocap_quat[:] = np.asarray(mocap_quat, np.float64)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        self.renderer.update_scene(d, self.cams[camera], self.opt)
        if out is None:
            out = np.empty((self.height, self.width, 3), np.uint8)
        self.renderer.render(out=out)
        return out

    def render(self, qpos, mocap_pos, mocap_quat, camera: str = PRESENT_CAMERA) -> np.ndarray:
        """Frames uint8 [T, H, W, 3] of T recorded states."""
        qpos, mpos, mquat = (np.asarray(a, np.float64) for a in (qpos, mocap_pos, mocap_quat))
        T = qpos.shape[0]
        if qpos.shape[1:] != (self.model.nq,) or mpos.shape != (T, self.model.nmocap, 3) \
                or mquat.shape != (T, self.model.nmocap, 4):
            raise ValueError(f"present: states qpos {qpos.shape}, mocap_pos {mpos.shape}, mocap_quat "
                             f"{mquat.shape}; expected [T, {self.model.nq}], [T, {self.model.nmocap}, 3], "
                             f"[T, {self.model.nmocap}, 4]")
        out = np.empty((T, self.height, self.width, 3), np.uint8)
        for t in range(T):
            self.render_one(qpos[t], mpos[t], mquat[t], camera, out=out[t])
        return out

    def close(self) -> None:
        self.renderer.close()
