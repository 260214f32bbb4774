"""The data-contract seam: the import graph, formats.py, rotations.py and the task registry.

(a) envs/ and policies/ never import each other, and the ground floor (formats, rotations, tasks)
imports nothing above it; (b) ``row_to_target`` equals, bit for bit, the two formulas it replaced;
(c) the rotation helpers round-trip; (d) mode strings are validated; (e) task ids come from one
registry and unknown ones are named with the known ones. No simulator is built here.
"""

from __future__ import annotations

import ast
import inspect
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from compliantvla import formats, rotations, tasks
from compliantvla.formats import POSITION_SCALE_M, ROTATION_SCALE_RAD, row_to_target

SRC = Path(__file__).resolve().parents[1] / "src" / "compliantvla"


# --- (a) the import graph ---------------------------------------------------------------------------


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module ``source`` (the text of ``module``) imports, anywhere in it (function-local,
    ``TYPE_CHECKING`` and conditional imports included), relative imports resolved; for
    ``from package import name`` both ``package`` and ``package.name`` (it may be a submodule)."""
    package = module if is_package else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            out.add(target)
            out.update(f"{target}.{alias.name}" for alias in node.names)
    return out


def _imports_of(path: Path) -> set[str]:
    return imported_modules(path.read_text(encoding="utf-8"), _module_name(path), path.name == "__init__.py")


def _inside(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def _violations(subpackage: str, forbidden: str) -> list[str]:
    found = []
    for path in sorted((SRC / subpackage).rglob("*.py")):
        bad = sorted(n for n in _imports_of(path) if _inside(n, forbidden))
        if bad:
            found.append(f"{path.relative_to(SRC)} imports {', '.join(bad)}")
    return found


def test_import_scanner_sees_function_local_relative_and_from_package_imports() -> None:
    source = (
        "import numpy as np\n"
        "def f():\n"
        "    from compliantvla.policies.base import ActionChunk\n"
        "    from ..policies import openpi\n"
        "    from compliantvla import envs\n"
        "    from . import robot\n"
    )
    found = imported_modules(source, "compliantvla.envs.mujoco.scene")
    assert {"compliantvla.policies.base", "compliantvla.envs.policies.openpi", "compliantvla.envs"} <= found
    assert "compliantvla.envs.mujoco.robot" in found
    assert any(_inside(n, "compliantvla.policies") for n in found)
    pkg = imported_modules("from .base import TaskSpec\n", "compliantvla.envs", is_package=True)
    assert "compliantvla.envs.base" in pkg


def test_envs_do_not_import_policies() -> None:
    assert _violations("envs", "compliantvla.policies") == []


def test_policies_do_not_import_envs() -> None:
    assert _violations("policies", "compliantvla.envs") == []


@pytest.mark.parametrize(
    ("module", "allowed"),
    [("formats.py", {"compliantvla.rotations"}), ("rotations.py", set()), ("tasks.py", set())],
)
def test_ground_floor_imports_nothing_above_it(module: str, allowed: set[str]) -> None:
    inside = {n for n in _imports_of(SRC / module) if _inside(n, "compliantvla")}
    # ``from compliantvla.rotations import f`` also yields "compliantvla.rotations.f"
    assert {n for n in inside if not any(n == a or n.startswith(a + ".") for a in allowed)} == set()


def test_importing_the_ground_floor_loads_no_other_compliantvla_module() -> None:
    code = (
        "import sys, compliantvla.formats, compliantvla.rotations, compliantvla.tasks\n"
        "print(sorted(m for m in sys.modules if m.startswith('compliantvla')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert eval(out) == [
        "compliantvla",
        "compliantvla.formats",
        "compliantvla.rotations",
        "compliantvla.tasks",
    ]


def test_old_homes_re_export_the_moved_names() -> None:
    from compliantvla import controller, policies
    from compliantvla.coach import base as coach_base
    from compliantvla.envs import base as envs_base
    from compliantvla.evaluation import metrics, protocol
    from compliantvla.policies import base as policies_base

    assert envs_base.Observation is formats.Observation and envs_base.TaskSpec is formats.TaskSpec
    assert envs_base.ImpedanceRange is coach_base.ImpedanceRange is formats.ImpedanceRange
    assert controller.RobotState is envs_base.RobotState is formats.RobotState
    for name in ("ACTION_DIM", "POSITION_SCALE_M", "ROTATION_SCALE_RAD", "ActionChunk", "PolicyError"):
        assert getattr(policies_base, name) is getattr(formats, name) is getattr(policies, name)
    for name in ("mat_to_quat", "quat_mul", "quat_conj", "quat_log", "rotvec_to_mat", "orientation_error"):
        assert getattr(controller, name) is getattr(rotations, name)
    assert protocol.STAGES == metrics.STAGES == formats.STAGES == ("baseline", "adaptor")
    assert metrics.OUTCOMES == formats.OUTCOMES


# --- (b) the one row-to-target formula ---------------------------------------------------------------


def _old_rodrigues(rv: np.ndarray) -> np.ndarray:
    """controller.rotvec_to_mat as it was before rotations.py."""
    th = float(np.linalg.norm(rv))
    if th < 1e-12:
        return np.eye(3)
    k = rv / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * (kx @ kx)


def _old_adaptor_target(
    pos: np.ndarray, rot: np.ndarray, action: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """adaptor.Adaptor.set_action's target before formats.py."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    commanded = POSITION_SCALE_M * a[:3]
    return pos + commanded, _old_rodrigues(ROTATION_SCALE_RAD * a[3:6]) @ rot


def _old_scene_target(pos: np.ndarray, rot: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """envs/mujoco/scene.py FrankaScene.action_target before formats.py."""
    p = pos + POSITION_SCALE_M * np.clip(action[:3], -1, 1)
    r = _old_rodrigues(ROTATION_SCALE_RAD * np.clip(action[3:6], -1, 1)) @ rot
    return p, r


def _rows(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    rows = [rng.uniform(-1.5, 1.5, 7) for _ in range(n)]  # some outside [-1, 1]: clipped
    rows += [np.zeros(7), np.r_[np.zeros(3), 1e-13, 0.0, 0.0, 1.0], np.r_[np.ones(6), -1.0]]
    return rows


def test_row_to_target_is_bit_identical_to_both_old_formulas() -> None:
    rng = np.random.default_rng(0)
    for row in _rows(rng, 300):
        pos = rng.normal(0.0, 0.5, 3)
        rot = rotations.rotvec_to_mat(rng.normal(0.0, 1.5, 3))
        new_p, new_r = row_to_target(pos, rot, row)
        for old_p, old_r in (_old_adaptor_target(pos, rot, row), _old_scene_target(pos, rot, row)):
            assert np.array_equal(new_p, old_p) and np.array_equal(new_r, old_r)


def test_adaptor_and_maniskill_use_the_row_deltas() -> None:
    from compliantvla.adaptor import Adaptor
    from compliantvla.envs.maniskill import MS_POS_SCALE_M, MS_ROT_SCALE_RAD, ManiSkillEnv

    rng = np.random.default_rng(1)
    adaptor = Adaptor()
    state = formats.RobotState.zeros()
    for row in _rows(rng, 50):
        state.tcp_pos_base_m[:] = rng.normal(0.0, 0.5, 3)
        state.tcp_rot_base[:] = rotations.rotvec_to_mat(rng.normal(0.0, 1.0, 3))
        adaptor.set_action(state, row)
        want_p, want_r = _old_adaptor_target(state.tcp_pos_base_m, state.tcp_rot_base, row)
        assert np.array_equal(adaptor.target_pos_base_m, want_p) and np.array_equal(
            adaptor.target_rot_base, want_r
        )
        assert np.array_equal(adaptor.commanded_motion_m, POSITION_SCALE_M * np.clip(row[:3], -1.0, 1.0))
        # ManiSkill's pd_ee_delta_pose action, as it was computed before (no env needed for it)
        a = np.clip(row, -1.0, 1.0)
        old = np.empty(7)
        old[:3] = a[:3] * POSITION_SCALE_M / MS_POS_SCALE_M
        old[3:6] = rotations.rotvec_to_xyz_euler(-a[3:6] * ROTATION_SCALE_RAD) / MS_ROT_SCALE_RAD
        old[6] = -a[6]
        assert np.array_equal(ManiSkillEnv.ms_action(None, row), np.clip(old, -1.0, 1.0))  # type: ignore[arg-type]


# --- (c) rotations -------------------------------------------------------------------------------------


def _random_rotvecs(rng: np.random.Generator) -> list[np.ndarray]:
    axes = [a / np.linalg.norm(a) for a in rng.normal(size=(40, 3))]
    angles = [0.0, 1e-13, 1e-9, 1e-6, 0.3, 1.0, 2.0, 3.0, math.pi - 1e-3, math.pi - 1e-6, math.pi - 1e-9]
    return [ax * th for ax in axes for th in angles]


def test_rotvec_mat_quat_log_round_trip_incl_near_zero_and_near_pi() -> None:
    rng = np.random.default_rng(2)
    for rv in _random_rotvecs(rng):
        rot = rotations.rotvec_to_mat(rv)
        assert np.allclose(rot @ rot.T, np.eye(3), atol=1e-12) and np.linalg.det(rot) == pytest.approx(1.0)
        q = rotations.mat_to_quat(rot)
        assert q[0] >= 0.0 and np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
        back = rotations.quat_log(q)
        assert np.array_equal(back, rotations.mat_to_rotvec(rot))
        angle = float(np.linalg.norm(rv))
        # near pi the axis is ill-conditioned in the matrix (R - R^T ~ sin(angle)): compare rotations
        assert np.allclose(rotations.rotvec_to_mat(back), rot, atol=1e-9)
        if angle < math.pi - 1e-4:
            assert np.allclose(back, rv, atol=1e-9)
        else:
            assert abs(float(np.linalg.norm(back)) - angle) < 1e-7


def test_quaternion_algebra_and_orientation_error() -> None:
    rng = np.random.default_rng(3)
    for rv in _random_rotvecs(rng)[::7]:
        r1 = rotations.rotvec_to_mat(rv)
        r2 = rotations.rotvec_to_mat(rng.normal(size=3))
        q1, q2 = rotations.mat_to_quat(r1), rotations.mat_to_quat(r2)
        prod = rotations.quat_mul(q1, q2)  # r1 @ r2, up to the quaternion's sign
        assert np.allclose(rotations.rotvec_to_mat(rotations.quat_log(prod)), r1 @ r2, atol=1e-9)
        assert np.allclose(rotations.quat_mul(q1, rotations.quat_conj(q1)), [1.0, 0.0, 0.0, 0.0], atol=1e-15)
        e = rotations.orientation_error(r1 @ r2, r2)  # R_d = exp(e) R
        assert np.allclose(rotations.rotvec_to_mat(e) @ r2, r1 @ r2, atol=1e-9)
    e = rotations.orientation_error(rotations.rotvec_to_mat(np.array([0.0, 0.0, 3.3])), np.eye(3))
    assert np.allclose(e, [0.0, 0.0, 3.3 - 2.0 * math.pi])  # the shortest way


def test_axis_angle_skew_xyzw_and_euler_helpers() -> None:
    rng = np.random.default_rng(4)
    for _ in range(50):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = float(rng.uniform(-math.pi, math.pi))
        u = rng.normal(size=3)
        assert np.allclose(rotations.skew(axis) @ u, np.cross(axis, u))
        rot = rotations.axis_angle_to_mat(axis, angle)
        assert np.allclose(rot, rotations.rotvec_to_mat(axis * angle), atol=1e-15)
        # robosuite's scalar-last quaternion of the same rotation, w >= 0: the same rotation vector
        w, x, y, z = rotations.mat_to_quat(rot)
        assert np.allclose(
            rotations.quat_xyzw_to_axis_angle(np.array([x, y, z, w])), rotations.mat_to_rotvec(rot)
        )
        a, b, c = rotations.rotvec_to_xyz_euler(axis * angle)
        ex, ey, ez = np.eye(3)
        rebuilt = (
            rotations.rotvec_to_mat(ex * a)
            @ rotations.rotvec_to_mat(ey * b)
            @ rotations.rotvec_to_mat(ez * c)
        )
        assert np.allclose(rebuilt, rot, atol=1e-9)
    assert np.array_equal(rotations.quat_xyzw_to_axis_angle(np.array([0.0, 0.0, 0.0, 1.0])), np.zeros(3))


# --- (d) mode strings -------------------------------------------------------------------------------------


def _mode_cases() -> list[tuple[object, str]]:
    from compliantvla.adaptor import AdaptorConfig
    from compliantvla.coach.factory import CoachSpec
    from compliantvla.evaluation.protocol import ProtocolConfig

    range_ = formats.ImpedanceRange(300.0, 1500.0)
    return [
        (lambda: ProtocolConfig(violation_rate="physic"), "'env', 'physics'"),
        (lambda: AdaptorConfig(orientation_damping="units"), "'unit', 'unit_capped', 'lambda'"),
        (lambda: AdaptorConfig(alpha_mode="axes"), "'axis', 'norm'"),
        (lambda: CoachSpec(kind="openai", mode="two-step"), "'two_step', 'combined'"),
        (
            lambda: formats.TaskSpec("X", "x", 10, 20.0, 1000.0, range_, motion_axis_role="push"),
            "'free', 'transmit'",
        ),
    ]


@pytest.mark.parametrize("case", range(5))
def test_unknown_mode_strings_raise_naming_the_allowed_set(case: int) -> None:
    build, allowed = _mode_cases()[case]
    with pytest.raises(ValueError, match=f"must be one of {allowed}; got"):
        build()  # type: ignore[operator]


def test_known_mode_strings_pass_and_the_sets_are_the_ones_used() -> None:
    from compliantvla.adaptor import AdaptorConfig
    from compliantvla.coach.library import AXIS_ROLES
    from compliantvla.coach.vlm import MODES
    from compliantvla.evaluation.protocol import ProtocolConfig

    for rate in formats.VIOLATION_RATES:
        ProtocolConfig(violation_rate=rate)
    for damping in formats.ORIENTATION_DAMPING_MODES:
        for alpha in formats.ALPHA_MODES:
            AdaptorConfig(orientation_damping=damping, alpha_mode=alpha)
    assert set(MODES) == set(formats.COACH_MODES) and set(AXIS_ROLES) == set(formats.MOTION_AXIS_ROLES)
    with pytest.raises(ValueError, match="must be one of"):
        formats.check_choice("x", None, ("a",))


def test_stage_and_outcome_names() -> None:
    assert formats.STAGES == ("baseline", "adaptor")
    assert formats.OUTCOMES == ("success", "force_violation", "timeout", "error", "task_failure")
    assert formats.Outcome.SUCCESS == "success" and str(formats.Stage.ADAPTOR) == "adaptor"


# --- (e) the task registry ---------------------------------------------------------------------------


def test_unknown_task_ids_raise_listing_the_known_ones() -> None:
    from compliantvla.evaluation.runner import make_env, validate_tasks
    from compliantvla.policies.scripted.registry import stand_in

    for call in (
        lambda: tasks.task_entry("T9"),
        lambda: validate_tasks(("R1", "T9")),
        lambda: make_env("T9"),
        lambda: stand_in("T9"),
    ):
        with pytest.raises(ValueError, match="T9") as info:
            call()
        assert isinstance(info.value, tasks.UnknownTaskError)
        assert str(info.value).endswith("known tasks: R1, R2, T1, T2, T2b, T3, T4, T5, T6, T7, T8")
    with pytest.raises(ValueError, match="no stand-in policy for task 'T2b'"):
        stand_in("T2b")


def test_cli_names_unknown_task_without_a_traceback(capsys: pytest.CaptureFixture[str]) -> None:
    from compliantvla.cli import main

    assert main(["run", "--task", "T9", "--out", "unused"]) == 2
    err = capsys.readouterr().err
    assert "unknown task(s) T9; known tasks: R1, R2" in err and "Traceback" not in err


def test_every_list_of_task_ids_derives_from_the_registry() -> None:
    from compliantvla.coach.library import load_library
    from compliantvla.envs.libero import LIBERO_TASKS
    from compliantvla.envs.maniskill import MANISKILL_TASKS
    from compliantvla.envs.mujoco.tasks import TASKS as MUJOCO_TASKS
    from compliantvla.evaluation.runner import LIBERO_TASK_IDS, MANISKILL_TASK_IDS
    from compliantvla.policies.scripted.libero import LIBERO_STAND_INS
    from compliantvla.policies.scripted.registry import STAND_INS

    assert tasks.TASK_IDS == ("R1", "R2", "T1", "T2", "T2b", "T3", "T4", "T5", "T6", "T7", "T8")
    assert set(MUJOCO_TASKS) == set(tasks.task_ids("mujoco")) == {"R1", "R2"}
    assert {t: cls.task.task_id for t, cls in MUJOCO_TASKS.items()} == {"R1": "R1", "R2": "R2"}
    assert tuple(MANISKILL_TASKS) == MANISKILL_TASK_IDS == tasks.task_ids("maniskill")
    assert tuple(LIBERO_TASKS) == LIBERO_TASK_IDS == tasks.task_ids("libero")
    assert all(spec.spec.task_id == t for t, spec in MANISKILL_TASKS.items())
    assert set(LIBERO_STAND_INS) == set(tasks.task_ids("libero"))
    assert set(STAND_INS) == {t for t, e in tasks.TASKS.items() if e.stand_in is not None}
    scenario_tasks = {t for sc in load_library().scenarios for t in sc.tasks}
    assert scenario_tasks <= set(tasks.TASK_IDS)
    for entry in tasks.TASKS.values():  # every import path resolves (no simulator is imported)
        assert inspect.isclass(tasks.load(entry.env_factory))
    with pytest.raises(ValueError, match="module:attribute"):
        tasks.load("compliantvla.formats")


# --- the Env protocol ------------------------------------------------------------------------------------


def test_every_backend_implements_every_env_method_the_loop_calls() -> None:
    from compliantvla.envs.base import Env

    methods = [n for n, v in vars(Env).items() if inspect.isfunction(v) and not n.startswith("_")]
    assert {"reset", "observe", "render", "success", "failure", "task_metrics", "step_baseline"} <= set(
        methods
    )
    assert {"robot_state", "apply", "tick", "end_step", "close"} <= set(methods)
    for entry in tasks.TASKS.values():
        cls = tasks.load(entry.env_factory)
        missing = [m for m in methods if not inspect.isfunction(getattr(cls, m, None))]
        assert missing == [], f"{cls.__name__} lacks {missing}"
        if entry.backend != "mujoco":  # FrankaScene sets its gains per instance
            assert cls.baseline_gains is None
