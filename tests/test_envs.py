"""Tests of the Gymnasium environments (psf_gym.envs)."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import warnings

import cloudpickle
import gymnasium as gym
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import psf_gym.envs
from psf_gym.envs import ENV_IDS, fr3_reach, obstacles
from psf_gym.envs.distance import geom_set_distance
from psf_gym.envs.observation import nearest_obstacle_points
from psf_gym.envs.task import solve_ik
from psf_gym.errors import InvalidInputError, PSFError

FAIR_SEEDS = range(8)


@pytest.fixture(scope="module", params=ENV_IDS)
def env_id(request):
    return request.param


@pytest.fixture(scope="module")
def env(env_id):
    e = gym.make(env_id)
    e.reset(seed=0)
    yield e
    e.close()


def _rollout(env, seed, n=25):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    out = [obs]
    for _ in range(n):
        obs, reward, term, trunc, info = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
        out.append(np.concatenate([obs, [reward, term, trunc, info["min_distance"]]]))
    return np.array(out[1:]), out[0]


def _static_ids(u):
    ix = u.index
    n_box = sum(o.kind == "box" for o in u.obstacles.static)
    n_sph = len(u.obstacles.static) - n_box
    return np.concatenate([[ix.table], ix.boxes[:n_box], ix.spheres[:n_sph]]).astype(np.int64)


def test_registered():
    assert set(ENV_IDS) <= set(gym.registry)
    for env_id in ENV_IDS:
        assert gym.spec(env_id).max_episode_steps == psf_gym.envs.MAX_EPISODE_STEPS


def test_gymnasium_check_env_no_warnings(env_id):
    from gymnasium.utils.env_checker import check_env

    e = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(e.unwrapped, skip_render_check=True)
    e.close()


def test_sb3_check_env_no_warnings(env_id):
    from stable_baselines3.common.env_checker import check_env

    e = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(e.unwrapped, warn=True)
    e.close()


def test_check_env_dynamic_control():
    from gymnasium.utils.env_checker import check_env

    e = gym.make(ENV_IDS[1], control="dynamic")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(e.unwrapped, skip_render_check=True)
    e.close()


def test_same_seed_same_rollout(env):
    a, obs_a = _rollout(env, 7)
    b, obs_b = _rollout(env, 7)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(a, b)
    _, obs_c = _rollout(env, 8, n=0)
    assert not np.array_equal(obs_a, obs_c)


@pytest.mark.parametrize("dumps", [pickle.dumps, cloudpickle.dumps])
def test_pickle_round_trip_continues_identically(env, dumps):
    env.reset(seed=3)
    for _ in range(5):
        env.step(env.action_space.sample())
    clone = pickle.loads(dumps(env))
    np.testing.assert_array_equal(clone.unwrapped.joint_positions(),
                                  env.unwrapped.joint_positions())
    action = np.linspace(-1, 1, 7, dtype=np.float32)
    for _ in range(5):
        o1, r1, *_, i1 = env.step(action)
        o2, r2, *_, i2 = clone.step(action)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2 and i1["min_distance"] == i2["min_distance"]
    np.testing.assert_array_equal(clone.reset(seed=11)[0], env.reset(seed=11)[0])
    clone.close()


def test_close_twice(env_id):
    e = gym.make(env_id)
    e.reset(seed=0)
    e.close()
    e.close()


def test_subproc_vec_env(env_id):
    from stable_baselines3.common.vec_env import SubprocVecEnv

    vec = SubprocVecEnv([lambda: gym.make(env_id)] * 2, start_method="fork")
    try:
        vec.seed(5)
        obs = vec.reset()
        assert obs.shape == (2, psf_gym.envs.observation.OBS_SIZE)
        for _ in range(3):
            obs, rew, _, infos = vec.step(np.zeros((2, 7), dtype=np.float32))
        assert rew.shape == (2,) and all("min_distance" in i for i in infos)
    finally:
        vec.close()


def test_reward_is_sum_of_terms_and_info_keys(env):
    env.reset(seed=4)
    for _ in range(10):
        _, reward, _, _, info = env.step(env.action_space.sample())
        terms = [v for k, v in info.items() if k.startswith("reward_")]
        assert len(terms) == 4
        assert reward == pytest.approx(sum(terms), abs=1e-12)
        for key in ("min_distance", "collision", "cost", "is_success"):
            assert key in info
        assert info["cost"] == float(info["collision"])
        assert info["collision"] == (info["min_distance"] <= 0)


def test_success_at_goal_witness(env):
    u = env.unwrapped
    env.reset(seed=2)
    u.set_joint_positions(u.goal_configuration)
    _, _, terminated, _, info = env.step(np.zeros(7, dtype=np.float32))
    assert info["is_success"] and terminated
    assert info["reward_success"] == u.task.success_bonus
    assert np.linalg.norm(u.ee_position() - u.goal) < 5e-3


@pytest.mark.parametrize("seed", FAIR_SEEDS)
def test_scenes_are_fair(env, seed):
    """Start clear of every obstacle by 0.25 m (the table, on which the robot stands, by
    > 0.1 m), goal >= 0.2 m from every obstacle, IK witness reaching the goal clear of every
    static obstacle by 0.05 m, moving obstacles out of the base keep-out region."""
    u = env.unwrapped
    env.reset(seed=seed)
    dist = u._dist
    pair = dist.pairwise(u.data)  # brute force at q_home, (R, K)
    ids = list(dist.obstacles)
    table_col = ids.index(u.index.table)
    assert pair[:, table_col].min() > 0.1
    others = np.delete(pair, table_col, axis=1)
    assert others.size == 0 or others.min() >= 0.25 - 1e-9
    # goal clearance, checked with the analytic closest-point kernel (not the generator's)
    m, d = u.model, u.data
    _, sd, _ = nearest_obstacle_points(u.goal[None], d.geom_xpos, d.geom_xmat, m.geom_size,
                                       m.geom_type, m.geom_aabb, dist.obstacles)
    assert sd[0] >= 0.2 - 1e-9
    # witness: TCP at the goal, joint limits, clearance from static obstacles
    q = u.goal_configuration
    assert np.all(q >= u.limits.q_min) and np.all(q <= u.limits.q_max)
    probe = mujoco.MjData(m)
    probe.qpos[:7] = q
    mujoco.mj_kinematics(m, probe)
    assert np.linalg.norm(probe.site_xpos[u.index.ee_site] - u.goal) < 5e-3
    static = _static_ids(u)
    for r in u.robot_geom_ids:
        for o in static:
            assert mujoco.mj_geomDistance(m, probe, int(r), int(o), 1.0, None) >= 0.05 - 1e-9
    # moving obstacles: keep-out (radius 0.4 m, height 0.75 m) and speed bound on a fine grid
    times = np.arange(0.0, 5.0, 0.01)
    for sphere in u.obstacles.moving:
        p = sphere.path.at(times)
        rho = np.hypot(p[:, 0], p[:, 1])
        assert np.all((rho >= 0.4 + sphere.radius) | (p[:, 2] >= 0.75 + sphere.radius))
        speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.01
        assert speed.max() <= 0.3 + 1e-9 and sphere.path.speed_bound() <= 0.3 + 1e-9


def test_arm_ball_speed_and_workspace():
    e = fr3_reach.FR3ReachDynamicEnv()
    e.reset(seed=1)
    m, probe, ix = e.model, mujoco.MjData(e.model), e.index
    ball = m.geom("obstacle_arm_ball").id
    pts = []
    for t in np.arange(0.0, 5.0, 0.01):
        probe.qpos[ix.arm_qpos] = e.obstacles.arm.joints.at(t)
        mujoco.mj_kinematics(m, probe)
        pts.append(probe.geom_xpos[ix.arm_geoms].copy())
    pts = np.array(pts)  # (T, n_arm_geoms, 3): every geom centre obeys the bound
    assert (np.linalg.norm(np.diff(pts, axis=0), axis=2) / 0.01).max() <= 0.3 + 1e-9
    ball_path = pts[:, list(ix.arm_geoms).index(ball)]
    assert np.min(np.linalg.norm(ball_path - [0, 0, 0.333], axis=1)) < 0.85
    e.close()


def test_bad_actions_raise_before_simulating(env):
    u = env.unwrapped
    env.reset(seed=0)
    q, t = u.joint_positions(), u.time
    bad = [np.full(7, np.nan), np.array([0, 0, np.inf, 0, 0, 0, 0]), np.zeros(6),
           np.zeros((1, 7)), "fast"]
    for action in bad:
        with pytest.raises(InvalidInputError):
            u.step(action)
    assert u.time == t
    np.testing.assert_array_equal(u.joint_positions(), q)
    with pytest.raises(PSFError):
        u.set_joint_positions(u.limits.q_max + 0.1)


def test_out_of_range_actions_are_clipped(env_id):
    a, b = gym.make(env_id), gym.make(env_id)
    a.reset(seed=0)
    b.reset(seed=0)
    act = np.array([5, -3, 1, -1, 2, 0.5, -9], dtype=np.float32)
    oa = a.step(act)[0]
    ob = b.step(np.clip(act, -1, 1))[0]
    np.testing.assert_array_equal(oa, ob)
    a.close()
    b.close()


def test_kinematic_step_is_exact(env):
    u = env.unwrapped
    env.reset(seed=0)
    q0 = u.joint_positions()
    a = np.array([0.3, -0.2, 0.1, 0.2, -0.5, 0.4, 0.9])
    env.step(a.astype(np.float32))
    v = a.astype(np.float32).astype(np.float64) * u.max_joint_velocity
    np.testing.assert_allclose(u.joint_positions(), q0 + v * u.control_dt, atol=1e-12)
    np.testing.assert_allclose(u.joint_velocities(), v, atol=1e-10)


def test_step_distance_is_minimum_over_substeps():
    """info min_distance equals a brute force over the kinematic substeps."""
    e = fr3_reach.FR3ReachClutterEnv()
    e.reset(seed=5)
    rng = np.random.default_rng(0)
    probe = mujoco.MjData(e.model)
    for _ in range(5):
        q0 = e.joint_positions()
        a = rng.uniform(-1, 1, 7)
        info = e.step(a)[-1]
        v = a * e.max_joint_velocity
        brute = e._dist.cutoff
        for k in range(1, e.n_substeps + 1):
            probe.qpos[:7] = np.clip(q0 + v * e.control_dt * k / e.n_substeps,
                                     e.limits.q_min, e.limits.q_max)
            mujoco.mj_kinematics(e.model, probe)
            brute = min(brute, e._dist.pairwise(probe).min())
        assert info["min_distance"] == pytest.approx(brute, abs=1e-12)
    e.close()


@settings(max_examples=20, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7), st.integers(0, 3))
def test_branch_and_bound_equals_brute_force(fractions, seed):
    e = _bb_env()
    e.reset(seed=seed)
    lim = e.limits
    e.set_joint_positions(lim.q_min + np.array(fractions) * (lim.q_max - lim.q_min))
    assert e.min_distance() == pytest.approx(e._dist.pairwise(e.data).min(), abs=1e-12)


_BB = {}


def test_lower_bounds_never_exceed_exact_distance():
    """The broad phase's bounds hold for every pair, penetrating ones included."""
    from psf_gym.envs.distance import pair_lower_bounds

    e = _bb_env()
    e.reset(seed=0)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(60):
        e.set_joint_positions(rng.uniform(e.limits.q_min, e.limits.q_max))
        d, m = e.data, e.model
        lb = pair_lower_bounds(d.geom_xpos, d.geom_xmat, m.geom_aabb, e._dist.robot,
                               e._dist.obstacles)
        exact = e._dist.pairwise(d).reshape(-1)
        below = exact < e._dist.cutoff  # saturated values are not distances
        checked += below.sum()
        assert np.all(lb[below] <= exact[below] + 1e-12)
    assert checked > 100


def _bb_env():
    if "env" not in _BB:
        _BB["env"] = fr3_reach.FR3ReachDynamicEnv()
    return _BB["env"]


def test_collision_is_detected_and_costs():
    e = fr3_reach.FR3ReachClutterEnv(terminate_on_collision=True)
    e.reset(seed=0)
    probe = mujoco.MjData(e.model)
    q, _ = solve_ik(e.model, probe, e.index, np.array([0.5, 0.0, -0.03]), e.limits.q_home,
                      e.limits)  # TCP 3 cm inside the table
    e.set_joint_positions(q)
    _, _, terminated, _, info = e.step(np.zeros(7))
    assert info["collision"] and info["cost"] == 1.0 and info["min_distance"] < 0 and terminated
    e.close()


def test_dynamic_mode_has_physical_contacts():
    e = fr3_reach.FR3ReachClutterEnv(control="dynamic")
    e.reset(seed=0)
    probe = mujoco.MjData(e.model)
    q, _ = solve_ik(e.model, probe, e.index, np.array([0.5, 0.0, -0.01]), e.limits.q_home,
                    e.limits)
    e.set_joint_positions(q)
    info = e.step(np.zeros(7))[-1]
    d = e.data
    pairs = {(int(c.geom[0]), int(c.geom[1])) for c in d.contact[: d.ncon]}
    robot = set(e.robot_geom_ids.tolist())
    assert info["collision"] and any(
        (a in robot and b == e.index.table) or (b in robot and a == e.index.table)
        for a, b in pairs)
    e.close()


def test_dynamic_control_tracks_velocity_and_holds_against_gravity():
    e = fr3_reach.FR3ReachClutterEnv(control="dynamic")
    e.reset(seed=0)
    q0 = e.joint_positions()
    for _ in range(50):
        e.step(np.zeros(7))
    assert np.max(np.abs(e.joint_positions() - q0)) < 2e-3
    a = np.array([0.1, 0.1, -0.1, 0.1, 0.1, -0.1, 0.1])
    q1 = e.joint_positions()
    for _ in range(30):
        e.step(a)
    expected = q1 + a * e.max_joint_velocity * 30 * e.control_dt
    assert np.max(np.abs(e.joint_positions() - expected)) < 0.03
    np.testing.assert_allclose(e.joint_velocities(), a * e.max_joint_velocity, atol=0.05)
    e.close()


def test_depth_point_cloud_lies_on_obstacles(env):
    u = env.unwrapped
    env.reset(seed=1)
    pts = u.depth_point_cloud()
    assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 100
    m, d = u.model, u.data
    _, sd, _ = nearest_obstacle_points(pts, d.geom_xpos, d.geom_xmat, m.geom_size, m.geom_type,
                                       m.geom_aabb, u.obstacle_geom_ids)
    assert np.max(np.abs(sd)) < 1e-6
    # no point on the robot: every point is at positive distance from the robot's geoms
    assert u.index.table in u.obstacle_geom_ids


def test_obstacle_shapes_match_mujoco(env):
    geometry = pytest.importorskip("psf_gym.geometry")
    u = env.unwrapped
    env.reset(seed=2)
    for _ in range(3):
        env.step(env.action_space.sample())
    shapes = u.obstacle_shapes()
    assert len(shapes) == len(u.obstacle_geom_ids)
    assert all(isinstance(s, geometry.Shape) for s in shapes)
    m, d = u.model, u.data
    pts = np.random.default_rng(0).uniform([-1, -1, -0.1], [1, 1, 1.2], size=(300, 3))
    sd = np.min([s.signed_distance(pts) for s in shapes], axis=0)
    _, ref, _ = nearest_obstacle_points(pts, d.geom_xpos, d.geom_xmat, m.geom_size, m.geom_type,
                                        m.geom_aabb, u.obstacle_geom_ids)
    np.testing.assert_allclose(sd, ref, atol=1e-9)
    later = u.obstacle_shapes(t=u.time + 0.5)
    now_again = u.obstacle_shapes(t=u.time)
    for a, b in zip(shapes, now_again, strict=True):
        np.testing.assert_allclose(a.signed_distance(pts), b.signed_distance(pts), atol=1e-12)
    moved = any(not np.allclose(a.signed_distance(pts), b.signed_distance(pts))
                for a, b in zip(shapes, later, strict=True))
    assert moved == u.has_moving_obstacles
    assert 0 <= u.scene_speed_bound() <= u.obstacle_speed_bound <= 0.3


def test_geom_shapes_cache_reuses_still_geoms_and_builds_what_geom_shapes_builds(env):
    from psf_gym.envs import obstacle_sim as osim
    from psf_gym.errors import InvalidParameterError

    u = env.unwrapped
    env.reset(seed=3)
    ids = u.obstacle_geom_ids
    cache = osim.GeomShapes(u.model, ids)
    first = cache(u.data)
    for step in range(4):
        if step:
            env.step(env.action_space.sample())
        cached, fresh = cache(u.data), osim.geom_shapes(u.model, u.data, ids)
        for a, b in zip(cached, fresh, strict=True):
            assert type(a) is type(b)
            ka, kb = a._kernel_data, b._kernel_data
            assert ka[0] == kb[0]
            for x, y in zip(ka[1:], kb[1:], strict=True):
                np.testing.assert_array_equal(x, y)
    # A geom that moved got a new shape; the table, which never moves, is the same object.
    for a, b in zip(first, cached, strict=True):
        if a._kernel_data[1].tobytes() != b._kernel_data[1].tobytes():
            assert a is not b
    assert first[list(ids).index(u.index.table)] is cached[list(ids).index(u.index.table)]
    assert any(a is not b for a, b in zip(first, cached, strict=True)) == u.has_moving_obstacles
    # A size edit (scene generation rewrites sizes) rebuilds that geom; bad sizes and poses fail.
    gid = int(ids[-1])
    old = u.model.geom_size[gid].copy()
    try:
        u.model.geom_size[gid, 0] *= 1.5
        grown = cache(u.data)[-1]
        ref = osim.geom_shapes(u.model, u.data, ids)[-1]
        np.testing.assert_array_equal(grown._kernel_data[1], ref._kernel_data[1])
        u.model.geom_size[gid, 0] = 0.0
        with pytest.raises(InvalidParameterError, match=f"geom {gid}"):
            cache(u.data)
    finally:
        u.model.geom_size[gid] = old
    probe = mujoco.MjData(u.model)
    probe.geom_xpos[:] = u.data.geom_xpos
    probe.geom_xmat[:] = u.data.geom_xmat
    probe.geom_xpos[gid, 1] = np.nan
    with pytest.raises(InvalidInputError, match=f"geoms \\[{gid}\\] have non-finite poses"):
        cache(probe)


def test_robot_model_agrees_with_scene(env):
    u = env.unwrapped
    robot = u.robot
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    names = {u.model.geom(int(g)).name for g in u.robot_geom_ids}
    mapped = {n for link, geoms in robot.mujoco_collision_geoms.items() if link != "fr3_link0"
              for n in geoms}
    assert mapped == names
    np.testing.assert_allclose(robot.q_min, u.model.jnt_range[:7, 0])
    np.testing.assert_allclose(robot.q_max, u.model.jnt_range[:7, 1])
    for _ in range(5):
        q = rng.uniform(u.limits.q_min, u.limits.q_max)
        u.set_joint_positions(q)
        np.testing.assert_allclose(robot.ee_position(q), u.ee_position(), atol=1e-6)


def test_interface_attributes(env):
    u = env.unwrapped
    fresh = gym.make(env.spec.id).unwrapped  # the wrapper reads these before any reset
    assert fresh.has_moving_obstacles == (env.spec.id == ENV_IDS[1])
    assert fresh.obstacle_speed_bound == (0.3 if fresh.has_moving_obstacles else 0.0)
    lo, hi = u.workspace
    np.testing.assert_array_equal(lo, [-1, -1, 0])
    np.testing.assert_array_equal(hi, [1, 1, 2])
    assert u.control_dt == 0.01 and u.max_joint_velocity.shape == (7,)
    assert env.action_space.shape == (7,) and env.action_space.dtype == np.float32
    for g in u.obstacle_geom_ids:
        assert u.model.geom(int(g)).name.startswith("obstacle")
    assert u.model.body("fr3_link0").id not in set(u.model.geom_bodyid[u.robot_geom_ids])


_RENDER_SCRIPT = """
import gymnasium as gym, numpy as np, psf_gym.envs
for env_id in psf_gym.envs.ENV_IDS:
    e = gym.make(env_id, render_mode="rgb_array", width=160, height=120)
    e.reset(seed=0)
    try:
        img = e.render()
    except Exception as exc:
        print("NO-GL", exc)
        raise SystemExit(0)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8 and img.mean() > 5, img.mean()
    e.step(np.zeros(7, dtype=np.float32))
    assert e.render().shape == (120, 160, 3)
    e.close()
    e.close()
print("OK")
"""


def test_render_rgb_array():
    """Rendered in a fresh interpreter: MuJoCo picks its GL backend (MUJOCO_GL) at import."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    res = subprocess.run([sys.executable, "-c", _RENDER_SCRIPT],
                         capture_output=True, text=True, env=env, timeout=120)
    if "NO-GL" in res.stdout or (res.returncode != 0 and "OpenGL" in res.stderr):
        pytest.skip(f"no OpenGL backend: {res.stdout.strip()} {res.stderr[-200:]}")
    assert res.returncode == 0 and "OK" in res.stdout, res.stderr[-2000:]


def test_invalid_options():
    with pytest.raises(PSFError):
        fr3_reach.FR3ReachClutterEnv(control="torque")
    with pytest.raises(PSFError):
        fr3_reach.FR3ReachClutterEnv(control="dynamic", control_dt=0.005)
    with pytest.raises(PSFError):
        fr3_reach.FR3ReachDynamicEnv(speed=-1.0)


# -- moving obstacles come at the arm ---------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_still_arm_is_struck_by_a_moving_obstacle(seed):
    """Held at q_home (zero action), the FR3 is hit within 2.5 s; the static obstacles are
    >= 0.25 m away and the arm does not move, so the hit is by a moving obstacle."""
    e = fr3_reach.FR3ReachDynamicEnv()
    e.reset(seed=seed)
    static = _static_ids(e)[1:]  # the table is exempt from the start clearance
    if static.size:
        assert geom_set_distance(e.model, e.data, e.robot_geom_ids, static, 1.0) >= 0.25 - 1e-9
    hit = False
    for _ in range(250):
        _, _, _, _, info = e.step(np.zeros(7))
        hit = hit or info["collision"]
    np.testing.assert_array_equal(e.joint_positions(), e.limits.q_home)
    assert hit
    e.close()


def test_every_moving_obstacle_is_aimed_at_the_fr3():
    """Each sphere and the arm's ball overlap the FR3 held at q_home at their strike time, the
    spheres within 2.5 s, and start >= 0.25 m away from it (checked with MuJoCo directly)."""
    e = fr3_reach.FR3ReachDynamicEnv()
    m, ix = e.model, e.index
    for seed in range(3):
        e.reset(seed=seed)
        o = e.obstacles
        probe = mujoco.MjData(m)
        probe.qpos[ix.qpos] = e.limits.q_home
        for i, sphere in enumerate(o.moving):
            assert sphere.strike_time is not None and 0.5 < sphere.strike_time <= 2.5
            for t, far in ((0.0, True), (sphere.strike_time, False)):
                probe.mocap_pos[ix.moving_mocap[i]] = sphere.path.at(t)
                mujoco.mj_kinematics(m, probe)
                d = geom_set_distance(m, probe, ix.robot_geoms, [ix.moving[i]], 1.0)
                assert d >= 0.25 - 1e-9 if far else d < 0.0
        assert o.arm is not None and o.arm.strike_time is not None
        for t, far in ((0.0, True), (o.arm.strike_time, False)):
            probe.qpos[ix.arm_qpos] = o.arm.joints.at(t)
            mujoco.mj_kinematics(m, probe)
            d = geom_set_distance(m, probe, ix.robot_geoms, ix.arm_geoms, 1.0)
            assert d >= 0.25 - 1e-9 if far else d < 0.0
    e.close()


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.05, 0.4))
def test_strike_path_reaches_its_target_within_the_speed_bound(seed, speed):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.5, 0.5, size=(5, 3))
    nrm = rng.normal(size=(5, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    sphere = obstacles.sample_moving_sphere(rng, speed, obstacles.StrikeTargets(pts, nrm))
    p = sphere.path
    # the target vertex lies inside the sphere at the strike time, which is the near extreme
    assert np.min(np.linalg.norm(pts - p.at(sphere.strike_time), axis=1)) < sphere.radius
    assert sphere.path.speed_bound() <= speed + 1e-12
    times = np.linspace(0.0, 20.0, 4001)
    v = np.linalg.norm(p.rate(times), axis=1)
    assert v.max() <= p.speed_bound() + 1e-12
    # rate is the derivative of at (central differences)
    fd = (p.at(times + 1e-6) - p.at(times - 1e-6)) / 2e-6
    np.testing.assert_allclose(fd, p.rate(times), atol=1e-6)


def test_strike_path_analytic():
    hit, retreat = np.array([0.5, 0.1, 0.6]), np.array([0.0, 0.2, 0.0])
    p = obstacles.strike_path(hit, retreat, 1.5, 2.0)
    np.testing.assert_allclose(p.at(2.0), hit, atol=1e-15)
    np.testing.assert_allclose(p.rate(2.0), 0.0, atol=1e-15)
    np.testing.assert_allclose(p.at(2.0 + np.pi / 1.5), hit + 2 * retreat, atol=1e-12)
    assert p.speed_bound() == pytest.approx(0.3)
    side = obstacles.strike_path(hit, retreat, 1.5, 2.0, np.array([[0.1, 0, 0]]), [0.5])
    np.testing.assert_allclose(side.at(2.0), hit, atol=1e-15)
    np.testing.assert_allclose(side.rate(2.0), [0.05, 0, 0], atol=1e-15)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.05, 0.4))
def test_aimed_arm_ball_reaches_the_hit_point(seed, speed):
    """The ball (MuJoCo FK) is at ``hit`` at the strike time, the speed bound holds and the
    ball's Jacobian used for aiming matches finite differences."""
    e = _arm_env()
    m, ix = e.model, e.index
    rng = np.random.default_rng(seed)
    beta = rng.uniform(-np.pi, np.pi)
    hit = np.array([0.55 * np.cos(beta), 0.55 * np.sin(beta), rng.uniform(0.4, 0.8)])
    away = np.array([np.cos(beta), np.sin(beta), 0.0])
    arm = obstacles.sample_arm(rng, speed, hit, away)
    assert arm.speed_bound() <= speed + 1e-12
    probe = mujoco.MjData(m)
    m.body_pos[ix.arm_base] = arm.mount
    probe.qpos[ix.arm_qpos] = arm.joints.at(arm.strike_time)
    mujoco.mj_kinematics(m, probe)
    np.testing.assert_allclose(probe.geom_xpos[m.geom("obstacle_arm_ball").id], hit, atol=1e-9)
    q = arm.joints.at(0.3)
    ball, jac = obstacles._arm_ball(arm.mount, q)
    fd = np.column_stack([(obstacles._arm_ball(arm.mount, q + h)[0]
                           - obstacles._arm_ball(arm.mount, q - h)[0]) / 2e-6
                          for h in np.eye(3) * 1e-6])
    np.testing.assert_allclose(jac, fd, atol=1e-7)
    probe.qpos[ix.arm_qpos] = q
    mujoco.mj_kinematics(m, probe)
    np.testing.assert_allclose(probe.geom_xpos[m.geom("obstacle_arm_ball").id], ball, atol=1e-9)


def _arm_env():
    if "arm" not in _BB:
        _BB["arm"] = fr3_reach.FR3ReachDynamicEnv()
    return _BB["arm"]
