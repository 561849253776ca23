"""One robot description, four kinematics: our D-H FK, pinocchio on the generated URDF, MuJoCo on
the generated MJCF, and roboticstoolbox's DHRobot agree within 1e-6 m and 1e-6 rad."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from common.robot import MJCF_PATH, ROBOT, URDF_PATH, generated_files
from common.robot.kinematics import fk, link_frames

N_CONFIGS = 1000
TOL = 1e-6


@pytest.fixture(scope="module")
def configs() -> np.ndarray:
    rng = np.random.default_rng(20261214)
    lower = np.array([j.lower_rad for j in ROBOT.joints])
    upper = np.array([j.upper_rad for j in ROBOT.joints])
    return rng.uniform(lower, upper, size=(N_CONFIGS, len(ROBOT.joints)))


def _errors(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """Position error (m) and rotation angle between two poses (rad)."""
    dp = float(np.linalg.norm(A[:3, 3] - B[:3, 3]))
    c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
    return dp, float(math.acos(max(-1.0, min(1.0, c))))


def _assert_close(name: str, ours: list[np.ndarray], theirs: list[np.ndarray]) -> None:
    worst_p = worst_r = 0.0
    for A, B in zip(ours, theirs):
        dp, dr = _errors(A, B)
        worst_p, worst_r = max(worst_p, dp), max(worst_r, dr)
    assert worst_p < TOL and worst_r < TOL, f"{name}: worst {worst_p:.2e} m, {worst_r:.2e} rad"


def test_generated_files_are_up_to_date():
    for path, text in generated_files().items():
        assert path.read_text() == text, f"{path.name} is stale: run `mobigrasp robot generate`"


def test_pinocchio_on_the_urdf_agrees(configs):
    import pinocchio as pin

    model = pin.buildModelFromUrdf(str(URDF_PATH))
    data = model.createData()
    frames = {name: model.getFrameId(name) for name in ("arm_base", "flange", "tcp", "camera_color_optical")}
    ours: dict[str, list] = {k: [] for k in ("flange", "tcp", "camera")}
    theirs: dict[str, list] = {k: [] for k in ours}
    for q in configs:
        qp = pin.neutral(model)
        for name, value in zip(ROBOT.arm_joint_names, q):
            qp[model.joints[model.getJointId(name)].idx_q] = value
        pin.forwardKinematics(model, data, qp)
        pin.updateFramePlacements(model, data)
        base = data.oMf[frames["arm_base"]].homogeneous
        for ours_name, frame in (("flange", "flange"), ("tcp", "tcp"), ("camera", "camera_color_optical")):
            theirs[ours_name].append(np.linalg.inv(base) @ data.oMf[frames[frame]].homogeneous)
            ours[ours_name].append(fk(q, ours_name))
    for name in ours:
        _assert_close(f"pinocchio {name}", ours[name], theirs[name])


def test_mujoco_on_the_mjcf_agrees(configs):
    model = mujoco.MjModel.from_xml_path(str(MJCF_PATH))
    data = mujoco.MjData(model)
    adr = [model.joint(name).qposadr[0] for name in ROBOT.arm_joint_names]
    arm_base, flange, camera = model.body("arm_base").id, model.body("flange").id, model.body("camera_color_optical").id
    tcp = model.site("tcp").id

    def pose(pos: np.ndarray, mat: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = mat.reshape(3, 3), pos
        return T

    ours: dict[str, list] = {k: [] for k in ("flange", "tcp", "camera")}
    theirs: dict[str, list] = {k: [] for k in ours}
    for q in configs:
        data.qpos[adr] = q
        mujoco.mj_kinematics(model, data)
        base = np.linalg.inv(pose(data.xpos[arm_base], data.xmat[arm_base]))
        theirs["flange"].append(base @ pose(data.xpos[flange], data.xmat[flange]))
        theirs["camera"].append(base @ pose(data.xpos[camera], data.xmat[camera]))
        theirs["tcp"].append(base @ pose(data.site_xpos[tcp], data.site_xmat[tcp]))
        for name in ours:
            ours[name].append(fk(q, name))
    for name in ours:
        _assert_close(f"mujoco {name}", ours[name], theirs[name])


def test_roboticstoolbox_dhrobot_agrees(configs):
    rtb = pytest.importorskip("roboticstoolbox")
    arm = rtb.DHRobot([
        rtb.RevoluteDH(d=j.d_m, a=j.a_m, alpha=j.alpha_rad, offset=j.theta_offset_rad, qlim=[j.lower_rad, j.upper_rad])
        for j in ROBOT.joints
    ], name="mobigrasp")
    ours = [fk(q) for q in configs]
    theirs = [np.asarray(arm.fkine(q).A) for q in configs]
    _assert_close("roboticstoolbox", ours, theirs)


def test_wrist_camera_intrinsics_match_the_description():
    model = mujoco.MjModel.from_xml_path(str(MJCF_PATH))
    cam = model.camera("wrist")
    fy = ROBOT.camera.color.height_px / 2 / math.tan(math.radians(cam.fovy[0]) / 2)
    assert fy == pytest.approx(ROBOT.camera.color.fy_px, abs=1e-6)
    assert tuple(model.cam_resolution[cam.id]) == (ROBOT.camera.color.width_px, ROBOT.camera.color.height_px)


def test_description_is_a_typical_mobile_manipulator():
    assert 0.65 <= ROBOT.reach_m <= 0.75 and ROBOT.payload_kg == 1.0
    assert len(link_frames([0.0] * 5)) == 5
    up = fk([0.0] * 5, "tcp")
    assert up[:3, 3] == pytest.approx((0, 0, ROBOT.joints[0].d_m + ROBOT.reach_m), abs=1e-9)  # the candle pose
    assert up[2, 2] == pytest.approx(1.0)  # tool pointing up
    with pytest.raises(ValueError, match="expected 5"):
        fk([0.0] * 4)
