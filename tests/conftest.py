import os

# dm_control and MuJoCo rendering must not try to open a display in CI.
os.environ.setdefault("MUJOCO_GL", "egl")
