"""Episodes of a LIBERO task written in LIBERO's own demonstration layout (LIBERO's ``create_dataset``).

One file per task, as LIBERO ships them::

    data/                  attrs: env_name, env_args (JSON), problem_info (JSON, language_instruction),
                                  bddl_file_name, bddl_file_content, macros_image_convention="opengl",
                                  tag="libero-v1", num_demos, total
      demo_<i>/            attrs: num_samples, init_state (states[0]), model_file (the MJCF)
        actions  (T, 7)    states (T, 1+nq+nv)    robot_states (T, 9) = gripper qpos, eef pos, eef quat
        rewards  (T,)      dones (T,)             (1 on the last step)
        obs/agentview_rgb, obs/eye_in_hand_rgb    (T, H, W, 3) uint8, bottom-up (robosuite's OpenGL rows)
        obs/ee_pos (T, 3)  obs/ee_ori (T, 3) axis-angle   obs/ee_states (T, 6)
        obs/gripper_states (T, 2)                 obs/joint_states (T, 7)

The proprioceptive keys are recomputed from each stored state (forward kinematics only), so the
file follows from the episode's states and images alone; :class:`eva_lab.data.demos.DemoFile`
reads it like any LIBERO file (images flipped upright, task and instruction from the attributes).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import h5py
import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from eva_lab.data.demos import Demo
from eva_lab.envs.libero_env import EEF_SITE, LiberoEnv

ARM_JOINTS = tuple(f"robot0_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("gripper0_finger_joint1", "gripper0_finger_joint2")


def proprioception(env: LiberoEnv, states: np.ndarray) -> dict[str, np.ndarray]:
    """LIBERO's per-step robot keys for each ``[time, qpos, qvel]`` state of ``env``'s task."""
    model = env.model
    data = mujoco.MjData(model)
    arm = [model.jnt_qposadr[model.joint(name).id] for name in ARM_JOINTS]
    fingers = [model.jnt_qposadr[model.joint(name).id] for name in FINGER_JOINTS]
    site = model.site(EEF_SITE).id
    rows: dict[str, list[np.ndarray]] = {"joint_states": [], "gripper_states": [], "ee_pos": [], "ee_quat": []}
    for state in states:
        data.qpos[:], data.qvel[:] = state[1 : 1 + model.nq], state[1 + model.nq :]
        mujoco.mj_kinematics(model, data)
        rows["joint_states"].append(data.qpos[arm].copy())
        rows["gripper_states"].append(data.qpos[fingers].copy())
        rows["ee_pos"].append(data.site_xpos[site].copy())
        rows["ee_quat"].append(Rotation.from_matrix(data.site_xmat[site].reshape(3, 3)).as_quat())
    out = {key: np.asarray(value, dtype=np.float64) for key, value in rows.items()}
    out["ee_ori"] = Rotation.from_quat(out["ee_quat"]).as_rotvec()
    out["ee_states"] = np.concatenate([out["ee_pos"], out["ee_ori"]], axis=1)
    return out


def _file_attrs(group: h5py.Group, env: LiberoEnv, demos: Sequence[Demo]) -> None:
    bddl = env.bddl_file
    group.attrs.update(
        env_name=type(env.robosuite_env).__name__,
        env_args=json.dumps({"type": 1, "env_name": type(env.robosuite_env).__name__, "env_kwargs": {}}),
        problem_info=json.dumps(
            {"problem_name": env.problem_name, "domain_name": "robosuite", "language_instruction": env.instruction}
        ),
        bddl_file_name=bddl,
        bddl_file_content=Path(bddl).read_text(),
        macros_image_convention="opengl",
        tag="libero-v1",
        num_demos=len(demos),
        total=sum(demo.length for demo in demos),
    )


def write_libero_file(path: str | os.PathLike[str], env: LiberoEnv, demos: Sequence[Demo]) -> Path:
    """Write ``demos`` (episodes of ``env``'s task, with states and images) as a LIBERO demonstration file."""
    path = Path(path)
    for demo in demos:
        if demo.task != env.task or demo.states is None:
            raise ValueError(f"episode {demo.key or demo.seed!r} is not a recorded episode of {env.task} with states")
    model_xml = env.robosuite_env.sim.model.get_xml()
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        _file_attrs(data, env, demos)
        for i, demo in enumerate(demos):
            group = data.create_group(f"demo_{i}")
            robot = proprioception(env, demo.states)
            last = np.eye(1, demo.length, demo.length - 1, dtype=np.uint8)[0]
            group.create_dataset("actions", data=np.asarray(demo.actions, dtype=np.float64))
            group.create_dataset("states", data=demo.states)
            group.create_dataset(
                "robot_states", data=np.concatenate([robot["gripper_states"], robot["ee_pos"], robot["ee_quat"]], 1)
            )
            group.create_dataset("rewards", data=last)
            group.create_dataset("dones", data=last)
            obs = group.create_group("obs")
            for view, frames in demo.images.items():
                obs.create_dataset(f"{view}_rgb", data=np.ascontiguousarray(frames[:, ::-1]))
            for key in ("ee_pos", "ee_ori", "ee_states", "gripper_states", "joint_states"):
                obs.create_dataset(key, data=robot[key])
            group.attrs.update(num_samples=demo.length, init_state=demo.states[0], model_file=model_xml)
    return path
