"""The scene in MJCF, and the GL context every env of one image size draws its frames with."""
from __future__ import annotations

import atexit
import weakref
from functools import lru_cache

import mujoco

from .geometry import *  # noqa: F401,F403  (the scene's dimensions)

_LIVE: "weakref.WeakSet[TabletopEnv]" = weakref.WeakSet()
_ATEXIT = False


def _close_all() -> None:
    """Frees GL contexts before interpreter teardown (else EGL complains in ``__del__``).
    Registered after the first GL context exists, so it runs before MuJoCo's
    ``eglTerminate`` (atexit runs last-registered first)."""
    for env in list(_LIVE):
        env.close()
    for frames in list(_Frames.shared.values()):
        frames.free()


class _Frames:
    """The offscreen GL context, MuJoCo render context and scene with which every tabletop env
    of one image size in this process draws its frames. Every env compiles the same scene and
    differs only in its state, lights and camera, which each draw takes from the env's own
    model, data and camera, so one context serves them all: an env costs no GL context of its
    own (a context of its own, with its first draw, is most of the cost of building an actor's
    envs: docs/measurements.md). Draws are made one at a time, from the thread that steps the
    envs."""

    shared: "dict[int, _Frames]" = {}

    @classmethod
    def acquire(cls, model: "mujoco.MjModel", size: int) -> "_Frames":
        """The process's frames for ``size``, created from ``model`` on first use."""
        global _ATEXIT
        frames = cls.shared.get(size)
        if frames is None:
            frames = cls.shared[size] = cls(model, size)
            if not _ATEXIT:
                atexit.register(_close_all)
                _ATEXIT = True
        frames.users += 1
        return frames

    def __init__(self, model: "mujoco.MjModel", size: int):
        from mujoco import gl_context

        self.size, self.users = size, 0
        self.gl = gl_context.GLContext(size, size) if gl_context.GLContext is not None else None
        if self.gl is not None:
            self.gl.make_current()
        self.con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.con)
        self.scene = mujoco.MjvScene(model, maxgeom=10000)
        self.option = mujoco.MjvOption()
        self.rect = mujoco.MjrRect(0, 0, size, size)

    def draw(self, model: "mujoco.MjModel", data: "mujoco.MjData", camera: "mujoco.MjvCamera") -> np.ndarray:
        """The frame of ``data`` under ``model``'s lights seen from ``camera``, uint8 [S, S, 3]."""
        mujoco.mjv_updateScene(model, data, self.option, None, camera, mujoco.mjtCatBit.mjCAT_ALL.value, self.scene)
        if self.gl is not None:
            self.gl.make_current()
        mujoco.mjr_render(self.rect, self.scene, self.con)
        out = np.empty((self.size, self.size, 3), np.uint8)
        mujoco.mjr_readPixels(out, None, self.rect, self.con)
        return np.ascontiguousarray(out[::-1]) if self.gl is not None else out

    def release(self) -> None:
        """One env fewer draws with these frames; the last one frees them."""
        self.users -= 1
        if self.users <= 0:
            self.free()

    def free(self) -> None:
        """Frees the GL and render contexts (the frames are no longer shared)."""
        if self.gl is not None:
            self.gl.free()
            self.gl = None
        if self.con is not None:
            self.con.free()
            self.con = None
        if _Frames.shared.get(self.size) is self:
            del _Frames.shared[self.size]


def _mjcf() -> str:
    """The scene's MJCF, identical for every task (tasks differ in layout and goal only)."""
    cubes = "\n".join(
        f'''    <body name="cube_{c}" pos="0 0 {CUBE_H}">
      <freejoint name="cube_{c}"/>
      <geom type="box" size="{CUBE_H} {CUBE_H} {CUBE_H}" rgba="{r} {g} {b} 1" mass="0.1"
            friction="1.0 0.005 0.0001" condim="4"/>
    </body>''' for c, (r, g, b) in COLOURS.items())
    br, bg, bb = CONTAINERS["bowl"]
    walls = "\n".join(
        f'      <geom type="box" size="0.008 {BOWL_R * 0.42:.4f} 0.018" pos="{BOWL_R * np.cos(a):.4f} '
        f'{BOWL_R * np.sin(a):.4f} 0.018" euler="0 0 {a:.4f}" rgba="{br} {bg} {bb} 1"/>'
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False))
    welds = "\n".join(f'    <weld name="grab_{c}" body1="hand" body2="cube_{c}" active="false" '
                      f'solref="0.01 1"/>' for c in COLOURS)
    pr, pg, pb = CONTAINERS["plate"]
    return f'''<mujoco model="tabletop">
  <compiler angle="radian"/>
  <option timestep="{TIMESTEP}" cone="elliptic" impratio="5"/>
  <visual>
    <quality shadowsize="0"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>
  <default><geom solref="0.005 1"/></default>
  <worldbody>
    <light name="sun" directional="true" pos="0 -0.3 1.5" dir="0 0.3 -1" diffuse="0.55 0.55 0.55"
           specular="0.1 0.1 0.1"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.5" rgba="0.25 0.27 0.30 1"/>
    <geom name="table" type="box" size="0.45 0.35 0.02" pos="0 0 -0.02" rgba="0.62 0.56 0.46 1"/>
    <body name="bowl" mocap="true" pos="0.15 0.1 0">
      <geom type="cylinder" size="{BOWL_R} 0.003" pos="0 0 0.003" rgba="{br} {bg} {bb} 1"/>
{walls}
    </body>
    <body name="plate" mocap="true" pos="-0.15 0.1 0">
      <geom type="cylinder" size="{PLATE_R} 0.004" pos="0 0 0.004" rgba="{pr} {pg} {pb} 1"/>
    </body>
{cubes}
    <body name="hand" mocap="true" pos="{HAND_START[0]} {HAND_START[1]} {HAND_START[2]}">
      <geom type="box" size="0.05 0.014 0.008" pos="0 0 0.043" rgba="0.15 0.15 0.17 1"/>
      <geom type="cylinder" size="0.008 0.025" pos="0 0 0.075" rgba="0.15 0.15 0.17 1"/>
      <body name="finger_l" pos="-0.006 0 0.01">
        <joint name="finger_l" type="slide" axis="-1 0 0" range="0 {OPEN_W}" damping="2"/>
        <geom type="box" size="0.006 0.012 0.025" mass="0.02" rgba="0.3 0.3 0.33 1" friction="1.5 0.005 0.0001"/>
      </body>
      <body name="finger_r" pos="0.006 0 0.01">
        <joint name="finger_r" type="slide" axis="1 0 0" range="0 {OPEN_W}" damping="2"/>
        <geom type="box" size="0.006 0.012 0.025" mass="0.02" rgba="0.3 0.3 0.33 1" friction="1.5 0.005 0.0001"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <exclude body1="finger_l" body2="finger_r"/>
    <exclude body1="hand" body2="finger_l"/>
    <exclude body1="hand" body2="finger_r"/>
  </contact>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="60" ctrlrange="0 {OPEN_W}"/>
    <position name="finger_r" joint="finger_r" kp="60" ctrlrange="0 {OPEN_W}"/>
  </actuator>
  <equality>
{welds}
  </equality>
</mujoco>'''


@lru_cache(maxsize=1)
def _model_xml() -> str:
    """The MJCF, built once per process."""
    return _mjcf()
