import numpy as np

from vmao_data.control.planning import rrt_connect, segment_free, shortcut


def wall(q):
    """Free unless inside a wall at x in [-0.1, 0.1] with a gap only at y > 0.8."""
    return not (-0.1 <= q[0] <= 0.1 and q[1] < 0.8)


def test_rrt_connect_finds_a_free_path_around_a_wall():
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    start, goal = np.array([-0.8, -0.5]), np.array([0.8, -0.5])
    assert not segment_free(start, goal, wall, 0.01)
    path = rrt_connect(start, goal, wall, lo, hi, np.random.default_rng(0), step=0.1, resolution=0.01)
    assert path is not None
    assert np.allclose(path[0], start) and np.allclose(path[-1], goal)
    assert all(segment_free(a, b, wall, 0.01) for a, b in zip(path, path[1:]))
    assert max(p[1] for p in path) > 0.8  # it went through the gap
    short = shortcut(path, wall, np.random.default_rng(1), resolution=0.01)
    assert len(short) <= len(path)
    assert all(segment_free(a, b, wall, 0.01) for a, b in zip(short, short[1:]))


def test_rrt_connect_is_deterministic_per_seed():
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    args = (np.array([-0.8, -0.5]), np.array([0.8, -0.5]), wall, lo, hi)
    a = rrt_connect(*args, np.random.default_rng(5), step=0.1, resolution=0.01)
    b = rrt_connect(*args, np.random.default_rng(5), step=0.1, resolution=0.01)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_rrt_connect_gives_up_when_goal_is_enclosed():
    def boxed(q):
        return not (np.abs(q - 0.5).max() < 0.2 and np.abs(q - 0.5).max() > 0.1)

    path = rrt_connect(np.array([-0.5, -0.5]), np.array([0.5, 0.5]), boxed, np.array([-1.0, -1.0]),
                       np.array([1.0, 1.0]), np.random.default_rng(0), step=0.1, resolution=0.01, max_iters=200)
    assert path is None


def test_timed_path_waits_for_the_slowest_joint():
    from vmao_data.control.sim import timed_path

    path = [np.zeros(7), np.r_[0.5, 0, 0, 0, 0.3, 0, 0], np.r_[0.5, 0, 0, 0, 0.3, 0, 0.6]]
    times, qs = timed_path(path, 1.0)
    np.testing.assert_allclose(times, [0.0, 0.5, 1.1])  # the fastest joint at 1 rad/s
    scale = np.r_[1, 1, 1, 1, 0.6, 0.6, 0.6]
    times, qs = timed_path(path, 1.0 * scale)
    np.testing.assert_allclose(times, [0.0, 0.5, 1.5])  # joint 7 moves 0.6 rad at 0.6 rad/s
    np.testing.assert_array_equal(qs, np.asarray(path))


def test_weak_joints_move_slower(catalog_assets):
    """Sawyer's 9 N m wrist joints follow paths at 0.6 of the arm speed and Panda's 12 N m ones at
    0.8; every other joint at the arm speed."""
    from pathlib import Path

    from vmao_data.control.arms import control_arms
    from vmao_data.scene import SceneConfig, build_scene

    for robot, expected in (("sawyer", [1, 1, 1, 1, 0.6, 0.6, 0.6]), ("panda", [1, 1, 1, 1, 1, 0.8, 0.8])):
        scene = build_scene(SceneConfig(asset="pliers_a", assets_dir=Path(catalog_assets), robot=robot, seed=0))
        for arm in control_arms(scene):
            np.testing.assert_allclose(arm.speed_scale, expected)


def test_path_clock_slows_down_as_the_arm_lags():
    from vmao_data.control.sim import PATH_LAG_SLOW, PATH_LAG_STOP, path_rate

    assert path_rate(0.0) == path_rate(PATH_LAG_SLOW) == 1.0
    assert abs(path_rate((PATH_LAG_SLOW + PATH_LAG_STOP) / 2) - 0.5) < 1e-12
    assert path_rate(PATH_LAG_STOP) == path_rate(1.0) == 0.0


def _transit_lag(sim, k, times, qs):
    """Largest joint distance of arm k from its path target while it follows ``(times, qs)``, and
    its final distance from the path's end (rad)."""
    a, lag, step = sim.arms[k], [0.0], sim.step

    def recording_step(n=1):
        step(n)
        if sim.joint_target[k] is not None:
            lag[0] = max(lag[0], float(np.abs(sim.joint_target[k] - sim.d.qpos[a.qpos]).max()))

    sim.step = recording_step
    sim.follow_joint_path(k, times, qs)
    del sim.step
    return lag[0], float(np.abs(sim.d.qpos[a.qpos] - qs[-1]).max())


def test_a_path_too_fast_for_the_wrist_waits_for_it(catalog_assets, monkeypatch):
    """Sawyer's wrist (9 N m) turned 1.5 rad at 4 rad/s cannot keep up: the path's clock waits, so the
    arm stays within ``PATH_LAG_STOP`` (and a little overshoot) of its path and ends on it (within the
    ~0.02 rad the OSC hold that follows leaves). With the clock never slowing (the code before the
    wait; measured: 1.23 rad behind, 0.93 rad short of the end) the arm is handed to OSC far off the
    planned posture."""
    from vmao_data.control import EpisodeConfig
    from vmao_data.control import sim as simmod
    from vmao_data.control.sim import PATH_LAG_STOP, EpisodeSim
    from vmao_data.scene import SceneConfig, build_scene

    scene = build_scene(SceneConfig(asset="pliers_b", assets_dir=catalog_assets, robot="sawyer", seed=0))

    def follow_fast():
        sim = EpisodeSim(scene, EpisodeConfig(seed=0))
        q0 = sim.d.qpos[sim.arms[0].qpos].copy()
        q1 = q0 + np.r_[0, 0, 0, 0, 1.5, 0, 0]
        return _transit_lag(sim, 0, np.array([0.0, 1.5 / 4.0]), np.stack([q0, q1]))

    lag, end = follow_fast()
    assert lag < PATH_LAG_STOP + 0.03, lag
    assert end < 0.05, end
    monkeypatch.setattr(simmod, "path_rate", lambda lag: 1.0)
    unpaced, short = follow_fast()
    assert unpaced > 3 * PATH_LAG_STOP and short > 0.5, (unpaced, short)
