"""Reference gaits: timing, displacement, symmetry, feet, ranges, loop closures, file formats."""

import functools

import mujoco
import numpy as np
import pytest

from cassie_model import robot
from dass_mjx import reference as ref

NAMES = sorted(ref.GAITS)


@functools.cache
def model():
    return robot.load_mj_model()


@functools.cache
def gait(name):
    return ref.load_gait(name)


@functools.cache
def checks(name):
    return ref.check_trajectory(gait(name), model())


def foot_heights(qpos):
    """(rows, 2) foot capsule bottom above the floor (site z minus capsule radius)."""
    m, d = model(), mujoco.MjData(model())
    radius = m.geom_size[m.geom("left-foot").id, 0]
    out = np.zeros((len(qpos), 2))
    for i, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        out[i] = d.site_xpos[robot.layout().foot_sites, 2] - radius
    return out


def test_cycle_constants():
    assert ref.CYCLE_PHASES == 28 and ref.CONTROL_DT == 0.03
    assert ref.CYCLE_TIME == pytest.approx(0.84)
    assert set(ref.GAITS) == {"in_place", "forward", "backward", "fast"}
    for spec in ref.GAITS.values():
        lo, hi = spec.speed_range
        assert lo <= spec.design_speed <= hi


@pytest.mark.parametrize("name", NAMES)
def test_period_and_policy_rate(name):
    traj = gait(name)
    assert traj.dt == ref.SIM_DT and traj.n == 1680
    assert traj.period == pytest.approx(ref.CYCLE_TIME)
    qpos, qvel = traj.policy_rate()
    assert qpos.shape == (28, 35) and qvel.shape == (28, 32)
    np.testing.assert_array_equal(qpos[5], traj.qpos[5 * 60])
    np.testing.assert_array_equal(qvel[27], traj.qvel[27 * 60])
    with pytest.raises(ValueError, match="multiple"):
        traj.policy_rate(0.0301)


@pytest.mark.parametrize("name", NAMES)
def test_displacement_per_cycle(name):
    traj, v = gait(name), ref.GAITS[name].design_speed
    assert traj.design_speed == v
    x = traj.qpos[:, 0]
    assert x[0] == pytest.approx(0.0, abs=1e-12)
    assert x[-1] + v * traj.dt == pytest.approx(x[0] + v * ref.CYCLE_TIME, abs=1e-9)
    assert checks(name)["cycle_displacement"] == pytest.approx(v * ref.CYCLE_TIME, abs=1e-9)
    np.testing.assert_allclose(traj.qpos[:, 1], 0.0, atol=1e-12)  # no lateral drift
    np.testing.assert_allclose(traj.qvel[:, 0], v, atol=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_halves_are_mirror_images(name):
    traj = gait(name)
    qpos, _ = traj.policy_rate()
    step = ref.GAITS[name].step_length
    for p in range(ref.HALF_PHASES):
        mirrored = robot.mirror_qpos(qpos[p])
        mirrored[0] += step
        np.testing.assert_allclose(mirrored, qpos[p + 14], atol=1e-12)
    half = traj.n // 2
    np.testing.assert_allclose(robot.mirror_qvel(traj.qvel[:half]), traj.qvel[half:], atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_feet_alternate(name):
    traj, spec = gait(name), ref.GAITS[name]
    h = foot_heights(traj.qpos[::10])  # every 5 ms
    assert np.all(h.min(axis=1) < 1e-6), "a foot must be on the ground at all times"
    half = len(h) // 2
    np.testing.assert_allclose(h[:half, 0], 0.0, atol=1e-6)  # left stance, first half
    np.testing.assert_allclose(h[half:, 1], 0.0, atol=1e-6)  # right stance, second half
    assert h[half:, 0].max() == pytest.approx(spec.step_height, abs=2e-3)
    assert h[:half, 1].max() == pytest.approx(spec.step_height, abs=2e-3)
    assert h.min() > -1e-6  # nothing below the floor
    c = checks(name)
    assert c["stance_slip"] < 1e-6 and c["foot_tilt_max"] < 1e-6


@pytest.mark.parametrize("name", NAMES)
def test_joint_ranges_and_loop_closures(name):
    traj = gait(name)
    assert ref.check_joint_ranges(model(), traj.qpos) == []
    assert checks(name)["max_loop_residual"] < 1e-4  # m; the brief's bound is 1 mm
    d = mujoco.MjData(model())  # direct look at the equality rows of mj_forward
    for q in traj.policy_rate()[0]:
        d.qpos[:] = q
        mujoco.mj_forward(model(), d)
        assert np.max(np.abs(d.efc_pos[: d.ne])) < 1e-4
    np.testing.assert_allclose(traj.qpos[:, robot.layout().spring_qpos], 0.0)


@pytest.mark.parametrize("name", NAMES)
def test_pelvis_height_and_posture(name):
    traj = gait(name)
    assert np.all(np.abs(traj.qpos[:, 2] - 1.0) < 0.05)
    np.testing.assert_allclose(traj.qpos[:, 3:7], [[1.0, 0.0, 0.0, 0.0]] * traj.n, atol=1e-12)


@pytest.mark.parametrize("name", ["forward", "fast"])
def test_qvel_integrates_to_qpos(name):
    traj = gait(name)
    nxt = np.roll(traj.qpos, -1, axis=0)
    nxt[-1, 0] += traj.cycle_displacement
    worst = 0.0
    for i in range(traj.n):
        q = traj.qpos[i].copy()
        mujoco.mj_integratePos(model(), q, 0.5 * (traj.qvel[i] + traj.qvel[(i + 1) % traj.n]), traj.dt)
        dq = np.zeros(model().nv)
        mujoco.mj_differentiatePos(model(), dq, 1.0, q, nxt[i])
        worst = max(worst, np.abs(dq).max())
    assert worst < 1e-5  # rad; one step moves up to ~2e-3 rad, trapezoid error is O(dt^3)


def test_shipped_files_match_generator():
    fresh = ref.generate_gait(ref.GAITS["forward"])
    np.testing.assert_allclose(fresh.qpos, gait("forward").qpos, atol=1e-9)
    meta = gait("forward").metadata
    assert meta["spec"]["design_speed"] == 0.4 and "checks" in meta and meta["dt"] == ref.SIM_DT


def test_npz_round_trip(tmp_path):
    traj = gait("forward")
    path = tmp_path / "g.npz"
    traj.save_npz(path)
    back = ref.ReferenceTrajectory.load_npz(path)
    assert (back.name, back.design_speed, back.dt) == (traj.name, traj.design_speed, traj.dt)
    np.testing.assert_array_equal(back.qpos, traj.qpos)
    np.testing.assert_array_equal(back.qvel, traj.qvel)
    assert back.metadata == traj.metadata


def test_authors_round_trip(tmp_path):
    traj = gait("backward")
    path = tmp_path / "stepdata.bin"
    traj.save_authors(path)
    assert path.stat().st_size == traj.n * 98 * 8
    rows = np.fromfile(path).reshape(-1, 98)
    np.testing.assert_array_equal(rows[:, 0], traj.time)
    np.testing.assert_array_equal(rows[:, 68:78], 0.0)  # torque columns: zeros (kinematic reference)
    np.testing.assert_array_equal(rows[:, 78:88], traj.qpos[:, robot.layout().motor_qpos])
    back = ref.ReferenceTrajectory.load_authors(path, name="backward", design_speed=-0.2)
    np.testing.assert_array_equal(back.qpos, traj.qpos)
    np.testing.assert_array_equal(back.qvel, traj.qvel)
    assert back.dt == traj.dt and back.design_speed == -0.2
    assert ref.ReferenceTrajectory.load_authors(path).design_speed == pytest.approx(-0.2, abs=1e-6)


def _write_npz(path, **overrides):
    traj = gait("in_place")
    arrays = dict(
        schema=np.array(ref.SCHEMA),
        schema_version=np.array(ref.SCHEMA_VERSION),
        name=np.array("x"),
        design_speed=np.array(0.0),
        dt=np.array(traj.dt),
        qpos=traj.qpos,
        qvel=traj.qvel,
        metadata=np.array("{}"),
    )
    arrays.update(overrides)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def test_npz_errors(tmp_path):
    load = ref.ReferenceTrajectory.load_npz
    traj = gait("in_place")
    corrupt = tmp_path / "corrupt.npz"
    traj.save_npz(corrupt)
    corrupt.write_bytes(corrupt.read_bytes()[:1000])
    with pytest.raises(ValueError, match="not a readable"):
        load(corrupt)
    with pytest.raises(ValueError, match="qpos must have shape"):
        load(_write_npz(tmp_path / "a.npz", qpos=traj.qpos[:, :34]))
    with pytest.raises(ValueError, match="rows"):
        load(_write_npz(tmp_path / "b.npz", qvel=traj.qvel[:-1]))
    with pytest.raises(ValueError, match="schema version 99"):
        load(_write_npz(tmp_path / "c.npz", schema_version=np.array(99)))
    with pytest.raises(ValueError, match="schema 'other'"):
        load(_write_npz(tmp_path / "d.npz", schema=np.array("other")))
    with pytest.raises(ValueError, match=r"missing keys \['qvel'\]"):
        load(_write_npz(tmp_path / "e.npz", qvel=None))


def test_authors_errors(tmp_path):
    load = ref.ReferenceTrajectory.load_authors
    path = tmp_path / "bad.bin"
    np.zeros(98 * 3 + 5).tofile(path)
    with pytest.raises(ValueError, match="multiple of 784"):
        load(path)
    rows = gait("forward").authors_rows()
    rows[7, 0] = 1.0  # time column broken
    rows.tofile(path)
    with pytest.raises(ValueError, match="time column"):
        load(path)
    rows = gait("forward").authors_rows()
    rows[:, 80] += 0.1  # motor positions no longer match qpos: wrong column layout
    rows.tofile(path)
    with pytest.raises(ValueError, match="motor position"):
        load(path)


def test_unknown_gait_and_bad_arrays():
    with pytest.raises(ValueError, match="unknown gait 'sideways'.*forward"):
        ref.load_gait("sideways")
    with pytest.raises(ValueError, match="qvel must have shape"):
        ref.ReferenceTrajectory("x", 0.0, 0.0005, np.zeros((10, 35)), np.zeros((10, 31)))
    with pytest.raises(ValueError, match="dt must be"):
        ref.ReferenceTrajectory("x", 0.0, 0.0, np.zeros((10, 35)), np.zeros((10, 32)))
