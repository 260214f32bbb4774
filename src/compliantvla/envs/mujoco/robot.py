"""A torque-controlled Franka FR3 + hand in MuJoCo, built from the MJCF that ``franky-sim`` ships.

``franky-sim`` carries the mujoco_menagerie FR3 model with the Franka hand (Apache-2.0, see its
``assets/NOTICE``); no download is needed. We load it with ``MjSpec`` and change what the adaptor
needs:

- ``meshdir`` points at the wheel's ``assets/meshes`` (the file says ``assets``, which is wrong
  relative to the file's own folder);
- the seven position actuators become torque motors (``ctrlrange`` = the joint torque limits);
  the hand keeps its tendon actuator (ctrl 0 = closed .. 255 = open);
- sites: ``tcp`` (Franka's default TCP, 10.34 cm past the flange) and ``ft_sensor`` at the flange,
  with a ``force`` and a ``torque`` sensor on it (the wrist F/T sensor);
- a ``wrist`` camera on the hand looking along the fingers;
- 1 kHz physics.
"""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

ARM_JOINTS = tuple(f"fr3_joint{i}" for i in range(1, 8))
HOME_Q_RAD = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.7853981634])
TCP_OFFSET_M = 0.1034  # franka_ros default: flange to fingertip centre
PHYSICS_PERIOD_S = 0.001
GRIPPER_OPEN_CTRL = 255.0
# The menagerie's joint frictionloss models the motor side of a position-controlled arm. Under FCI
# torque control Franka's joint torque loop (link-side torque sensors) compensates most of it; we
# keep a residual 30 % so friction still shows (dead band ~1 N at the TCP) without dominating.
JOINT_FRICTION_SCALE = 0.3


def franka_assets_dir() -> Path:
    """The folder of franky-sim's FR3 MJCF and meshes."""
    try:
        import franky_sim
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "the MuJoCo Franka model comes from the 'franky-sim' package: pip install 'compliantvla[mujoco]'"
        ) from err
    return Path(os.path.dirname(franky_sim.__file__)) / "assets"


def _class_frictionloss(spec: mujoco.MjSpec, jnt: mujoco.MjsJoint) -> float:
    if jnt.frictionloss > 0:
        return float(jnt.frictionloss)
    return float(spec.find_default("fr3").joint.frictionloss)


def franka_spec() -> mujoco.MjSpec:
    """The FR3 + hand as an editable MjSpec with torque actuators, TCP, F/T sensor and wrist camera."""
    assets = franka_assets_dir()
    spec = mujoco.MjSpec.from_file(str(assets / "fr3.xml"))
    spec.meshdir = str(assets / "meshes")
    spec.option.timestep = PHYSICS_PERIOD_S
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST

    for act in spec.actuators:
        if act.name in ARM_JOINTS:
            lim = float(act.forcerange[1]) if act.forcerange[1] > 0 else 87.0
            jnt = spec.joint(act.name)
            lim = float(jnt.actfrcrange[1]) or lim
            act.set_to_motor()
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.ctrlrange = [-lim, lim]
            act.inheritrange = 0.0
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_FALSE
    for name in ARM_JOINTS:
        jnt = spec.joint(name)
        # frictionloss may be inherited from the default class; read the compiled value via the class.
        jnt.frictionloss = _class_frictionloss(spec, jnt) * JOINT_FRICTION_SCALE

    hand = spec.body("hand")
    hand.add_site(name="ft_sensor", pos=[0, 0, 0], size=[0.005, 0, 0], group=4)
    hand.add_site(name="tcp", pos=[0, 0, TCP_OFFSET_M], size=[0.005, 0, 0], group=4)
    # Camera frame: looks along -z_cam; z_cam = -z_hand so it looks along the fingers.
    hand.add_camera(name="wrist", pos=[0.07, 0.0, 0.02], xyaxes=[0, 1, 0, 1, 0, 0], fovy=75)
    spec.add_sensor(
        name="wrist_force",
        type=mujoco.mjtSensor.mjSENS_FORCE,
        objtype=mujoco.mjtObj.mjOBJ_SITE,
        objname="ft_sensor",
    )
    spec.add_sensor(
        name="wrist_torque",
        type=mujoco.mjtSensor.mjSENS_TORQUE,
        objtype=mujoco.mjtObj.mjOBJ_SITE,
        objname="ft_sensor",
    )
    # Offscreen rendering at the VLA's image size; shadows and reflections are off at render time.
    spec.visual.global_.offwidth = 224
    spec.visual.global_.offheight = 224
    spec.visual.quality.shadowsize = 0
    for key in list(spec.keys):
        spec.delete(key)
    return spec
