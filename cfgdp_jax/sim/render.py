"""Host-side batched rendering of the `head` and `wrist` cameras (mujoco.Renderer, EGL).

On a machine without a GPU, EGL runs Mesa's software rasteriser; shadows, reflections and
skybox are off, and per frame only mj_kinematics + mj_camlight run before update_scene (one
reused MjData and Renderer per model and resolution), so a 64x64 frame pair costs well under
a millisecond.
"""

from __future__ import annotations

import atexit

from typing import Mapping

import mujoco
import numpy as np

from cfgdp_jax.sim import spec

_CACHE: dict = {}


@atexit.register
def _close_all() -> None:
    """Close the cached GL contexts before interpreter teardown (avoids noisy __del__ errors)."""
    for _, r in _CACHE.values():
        try:
            r.close()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass
    _CACHE.clear()


class BatchRenderer:
    """Renders batches of states of one MjModel at height x width (uint8 RGB)."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int):
        self.model = model
        self.height, self.width = int(height), int(width)
        self.data = mujoco.MjData(model)
        self.renderer = mujoco.Renderer(model, self.height, self.width)
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        self.opt = mujoco.MjvOption()  # default option: sites (group 3) hidden
        self.cams = {c: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in spec.CAMERA_NAMES}

    def render(self, inputs: Mapping[str, np.ndarray], cameras=spec.CAMERA_NAMES) -> dict:
        """inputs: `qpos` [B, nq], `mocap_pos` [B, nmocap, 3], `mocap_quat` [B, nmocap, 4]
        (env.render_inputs, batched, as numpy). Returns {camera: uint8 [B, H, W, 3]}."""
        qpos = np.asarray(inputs["qpos"], np.float64)
        mpos = np.asarray(inputs["mocap_pos"], np.float64)
        mquat = np.asarray(inputs["mocap_quat"], np.float64)
        B = qpos.shape[0]
        if qpos.shape[1:] != (self.model.nq,):
            raise ValueError(f"render: qpos has shape {qpos.shape}, expected [B, {self.model.nq}]")
        out = {c: np.empty((B, self.height, self.width, 3), np.uint8) for c in cameras}
        m, d, r = self.model, self.data, self.renderer
        for i in range(B):
            d.qpos[:] = qpos[i]
            d.mocap_pos[:] = mpos[i]
            d.mocap_quat[:] = mquat[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_camlight(m, d)
            for c in cameras:
                r.update_scene(d, self.cams[c], self.opt)
                r.render(out=out[c][i])
        return out

    def close(self) -> None:
        self.renderer.close()


def get_renderer(model: mujoco.MjModel, height: int, width: int) -> BatchRenderer:
    """A cached BatchRenderer for (model, height, width) (one GL context each, reused)."""
    key = (id(model), int(height), int(width))
    if key not in _CACHE:
        _CACHE[key] = (model, BatchRenderer(model, height, width))  # keep model alive with it
    return _CACHE[key][1]

