"""Scene generation, the shortest-path check and the scene JSON format (cmrl_ti.sim.scene, cli.cmd_scene)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components
from scipy.spatial.distance import pdist, squareform

from cmrl_ti.config import SCENE_PRESETS, ArenaConfig, Config, ConfigError, SceneConfig, scene_preset
from cmrl_ti.sim.scene import (
    SCENE_FORMAT,
    Scene,
    _fit_radii,
    derive_seed,
    generate_pool,
    generate_scene,
    shortest_path,
    shortest_path_length_m,
)

ARENA = ArenaConfig()
BODY_M = 0.15


def _densest(preset: str) -> float:
    return SCENE_PRESETS[preset].density_radii_m[0]


@pytest.mark.parametrize("preset", ["nominal", "ultra-small", "large", "extra-large", "mixed"])
def test_poisson_spacing_holds_in_metres(preset):
    for seed in range(3):
        scene = generate_scene(preset, _densest(preset), seed)
        assert scene.num_cylinders >= 2
        assert pdist(scene.cylinders_m[:, :2]).min() >= scene.radius_m
        xy = scene.cylinders_m[:, :2]
        assert np.all(xy >= np.array(ARENA.obstacle_min_m)) and np.all(xy <= np.array(ARENA.obstacle_max_m))


def test_poisson_radius_sets_density():
    sparse = generate_scene("nominal", 4.0, 0).num_cylinders
    dense = generate_scene("nominal", 3.0, 0).num_cylinders
    # Roughly area / (radius^2 * ~1.5): about 45 at 3 m and 25 at 4 m over the 20 m x 30 m obstacle area.
    assert 30 <= dense <= 70 and 15 <= sparse <= 40 and dense > sparse


@pytest.mark.parametrize("preset", ["mixed", "extra-large", "large", "medium"])
def test_cylinders_never_overlap_and_keep_min_gap(preset):
    lo_m, hi_m = SCENE_PRESETS[preset].diameter_range_m
    for seed in range(4):
        cyl = generate_scene(preset, _densest(preset), seed).cylinders_m
        radii = cyl[:, 2]
        assert np.all(radii >= lo_m / 2) and np.all(radii <= hi_m / 2)
        dist = squareform(pdist(cyl[:, :2]))
        need = radii[:, None] + radii[None, :] + ARENA.min_gap_m
        np.fill_diagonal(dist, np.inf)
        assert np.all(dist >= need - 1e-9)


def test_fit_radii_shrinks_later_cylinder_and_drops_tiny_ones():
    centres = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 2.0]])
    radii = np.array([2.5, 2.5, 0.3])
    out, keep = _fit_radii(centres, radii, np.array([0, 1, 2]), min_gap_m=1.0, min_radius_m=0.005)
    assert keep.tolist() == [True, True, False]            # the third cannot fit next to the first at all
    assert out[0] == 2.5 and out[1] == pytest.approx(0.5)  # 4 - 2.5 - 1
    out, keep = _fit_radii(centres, radii, np.array([1, 0, 2]), min_gap_m=1.0, min_radius_m=0.005)
    assert out[1] == 2.5 and out[0] == pytest.approx(0.5) and keep.tolist() == [True, True, True]
    assert out[2] == 0.3                                   # shrinking the first made room for the third
    assert np.all(pdist(centres) >= pdist(out[:, None], lambda a, b: a[0] + b[0]) + 1.0)


def test_mixed_densest_exercises_shrinking():
    tight = 0
    for seed in range(4):
        cyl = generate_scene("mixed", 4.0, seed).cylinders_m
        slack = pdist(cyl[:, :2]) - pdist(cyl[:, 2:], lambda a, b: a[0] + b[0]) - ARENA.min_gap_m
        assert slack.min() > 0.0                           # strictly, even after float rounding
        tight += int(np.sum(slack < 1e-6))                 # a shrunk cylinder touches its minimum gap
    assert tight >= 3


def test_same_seed_identical_json_and_different_seed_differs(tmp_path):
    a, b = generate_scene("mixed", 4.5, 11), generate_scene("mixed", 4.5, 11)
    assert a == b
    a.save(tmp_path / "a.json")
    b.save(tmp_path / "b.json")
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    c = generate_scene("mixed", 4.5, 12)
    assert c != a
    assert c.cylinders_m.shape != a.cylinders_m.shape or not np.allclose(c.cylinders_m, a.cylinders_m)
    assert c.start_m != a.start_m and c.goal_m != a.goal_m


@pytest.mark.parametrize("preset", list(SCENE_PRESETS))
def test_every_scene_has_a_path_no_shorter_than_the_straight_line(preset):
    for seed in range(3):
        scene = generate_scene(preset, SCENE_PRESETS[preset].default_radius_m, seed)
        straight = math.dist(scene.start_m, scene.goal_m)
        assert math.isfinite(scene.shortest_path_m)
        assert scene.shortest_path_m >= straight - 1e-9
        if preset == "nominal":
            assert scene.shortest_path_m <= 1.5 * straight


def test_nominal_pool_paths_are_bounded():
    scenes = generate_pool(Config(), 12, seed=5)
    ratio = np.array([s.shortest_path_m / s.straight_line_m for s in scenes])
    assert np.all(ratio >= 1 - 1e-9) and np.all(ratio <= 1.5)


def test_path_around_one_cylinder_matches_tangent_arc_length():
    start, goal, centre_y = (0.0, 1.0, 3.0), (0.0, 21.0, 3.0), 11.0
    for radius_m in (0.3, 1.0, 2.0):
        reach, dist = radius_m + BODY_M, 10.0
        exact = 2 * math.sqrt(dist**2 - reach**2) + reach * (math.pi - 2 * math.acos(reach / dist))
        length, poly = shortest_path(np.array([[0.0, centre_y, radius_m]]), start, goal, arena=ARENA,
                                     body_radius_m=BODY_M)
        assert exact - 1e-9 <= length <= exact * 1.005
        assert np.allclose(poly[0], start[:2]) and np.allclose(poly[-1], goal[:2])


def test_empty_room_gives_straight_line_with_vertical_difference():
    start, goal = (-3.0, 1.0, 3.0), (4.0, 29.0, 4.0)
    assert shortest_path_length_m(np.zeros((0, 3)), start, goal, arena=ARENA, body_radius_m=BODY_M) == \
        pytest.approx(math.dist(start, goal), rel=1e-12)


def test_wall_of_cylinders_has_no_path():
    xs = np.arange(-10.0, 10.01, 1.0)
    wall = np.column_stack([xs, np.full_like(xs, 15.0), np.full_like(xs, 0.6)])
    assert shortest_path_length_m(wall, (0.0, 1.0, 3.0), (0.0, 29.0, 3.0), arena=ARENA, body_radius_m=BODY_M) is None
    # Opening one gap wide enough for the inflated body restores a path through it.
    gap = wall[np.abs(wall[:, 0]) > 1.5]
    assert shortest_path_length_m(gap, (0.0, 1.0, 3.0), (0.0, 29.0, 3.0), arena=ARENA, body_radius_m=BODY_M) \
        == pytest.approx(28.0)


def test_start_inside_obstacle_has_no_path():
    cyl = np.array([[0.0, 1.0, 0.5]])
    assert shortest_path_length_m(cyl, (0.0, 1.2, 3.0), (0.0, 29.0, 3.0), arena=ARENA, body_radius_m=BODY_M) is None


@pytest.mark.parametrize("preset", ["nominal", "extra-large", "mixed", "small"])
def test_start_and_goal_keep_clearance_and_stay_in_their_areas(preset):
    for seed in range(4):
        scene = generate_scene(preset, _densest(preset), seed)
        for point, lo, hi in ((scene.start_m, ARENA.start_min_m, ARENA.start_max_m),
                              (scene.goal_m, ARENA.goal_min_m, ARENA.goal_max_m)):
            assert all(a <= v <= b for v, a, b in zip(point, lo, hi))
            if scene.num_cylinders:
                surface = np.hypot(*(scene.cylinders_m[:, :2] - point[:2]).T) - scene.cylinders_m[:, 2]
                assert surface.min() >= ARENA.endpoint_clearance_m


def test_json_round_trip(tmp_path):
    scene = generate_scene("medium", 2.8, 3)
    path = tmp_path / "scene.json"
    scene.save(path)
    loaded = Scene.load(path)
    assert loaded == scene
    assert loaded.to_json_dict() == scene.to_json_dict()
    assert json.loads(path.read_text())["format"] == SCENE_FORMAT
    assert not list(tmp_path.glob(".*tmp"))  # the atomic write left no temporary behind
    with pytest.raises(ValueError):
        loaded.cylinders_m[0, 0] = 1.0  # read-only


def _user_scene(**changes):
    d = {"format": SCENE_FORMAT, "cylinders": [[0.0, 10.0, 0.5], [3.0, 20.0, 1.0]],
         "room": {"min_m": [-10, -2, 0], "max_m": [10, 38, 6]}, "start_m": [0, 1, 3], "goal_m": [0, 29, 3]}
    d.update(changes)
    return d


def test_user_written_scene_computes_missing_path(tmp_path):
    path = tmp_path / "user.json"
    path.write_text(json.dumps(_user_scene(shortest_path_m=None)))
    scene = Scene.load(path)
    assert scene.preset == "custom" and scene.body_radius_m == BODY_M
    assert 28.0 < scene.shortest_path_m < 28.5


MALFORMED = [
    ({"format": "cmrl-scene/0"}, '"format": expected "cmrl-scene/1"'),
    ({"cylinders": [[0, 10, 0.5], [1, 5, 0.3], [4, 5, 0.6], [1, 20, -0.1]]},
     '"cylinders"[3]: radius must be in (0, 100] m, got -0.1'),
    ({"cylinders": [[0, 10, 1e308]]}, '"cylinders"[0]: radius must be in (0, 100] m'),
    ({"cylinders": [[50, 10, 0.5]]}, '"cylinders"[0]: centre (50, 10) lies outside the room'),
    ({"cylinders": [[0, 10, 0.5, 1]]}, '"cylinders"[0]: expected a row'),
    ({"cylinders": [[0, "x", 0.5]]}, '"cylinders"[0]: expected a number'),
    ({"cylinders": [[0, 1.2, 0.5]]}, '"start_m": [0.0, 1.0, 3.0] lies inside cylinder 0'),
    ({"cylinders": [[0, 10, 0.5], [0.3, 29, 0.2]]}, '"goal_m": [0.0, 29.0, 3.0] is 0.100 m from the surface of cylinder 1'),
    ({"room": {"min_m": [0, 0, 0], "max_m": [0, 10, 6]}}, '"room": min_m'),
    ({"room": {"min_m": [-1e300, -2, 0], "max_m": [1e300, 38, 6]}}, '"room": extent'),
    ({"room": {"min_m": [-10, -2, 0], "max_m": [10, 38, float("inf")]}}, '"room"["max_m"][2]: must be finite'),
    ({"start_m": [0, 50, 3]}, '"start_m": [0.0, 50.0, 3.0] lies outside the flight region'),
    ({"start_m": [-9.9, 1, 3]}, '"start_m": [-9.9, 1.0, 3.0] lies outside the flight region'),  # touches a wall
    ({"start_m": [0, 1, 0.01]}, '"start_m": [0.0, 1.0, 0.01] lies outside the flight region'),  # below min altitude
    ({"min_altitude_m": 10}, '"min_altitude_m": must lie in [0, 5.85)'),
    ({"body_radius_m": 50}, '"body_radius_m": must be in (0, 5] m'),
    ({"goal_m": [0, 1.2, 3]}, '"goal_m": is 0.200 m from start_m, not further than the arrival radius'),
    ({"goal_m": [0, 29]}, '"goal_m": expected a list of 3 numbers'),
    ({"radius_m": -1}, '"radius_m": must be >= 0'),
    ({"cylinder": []}, '"cylinder": unknown key'),
]


@pytest.mark.parametrize("stored_path", [None, 40.0], ids=["path-computed", "path-stored"])
@pytest.mark.parametrize("changes, message", MALFORMED)
def test_malformed_scenes_are_rejected_naming_the_key(tmp_path, changes, message, stored_path):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({"shortest_path_m": stored_path, **_user_scene(**changes)}))
    with pytest.raises(ValueError) as info:
        Scene.load(path)
    assert str(info.value).startswith(f"{path}: ")
    assert message in str(info.value)


def test_stored_shortest_path_shorter_than_the_line_is_rejected(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(_user_scene(shortest_path_m=1.0)))
    with pytest.raises(ValueError, match='"shortest_path_m": 1.0 is shorter than the straight line 28.000 m'):
        Scene.load(path)
    path.write_text(json.dumps(_user_scene(shortest_path_m=28.0)))
    assert Scene.load(path).shortest_path_m == 28.0  # equal to the line: a free straight flight


def test_every_generated_scene_passes_validation():
    for preset in ("nominal", "ultra-small", "extra-large", "mixed"):
        for seed in range(3):
            generate_scene(preset, scene_preset(preset).default_radius_m, seed).validate()


def test_missing_key_not_json_and_missing_file(tmp_path):
    d = _user_scene()
    del d["format"]
    with pytest.raises(ValueError, match='scene.json: "format": missing key'):
        Scene.from_json_dict(d, source="scene.json")
    path = tmp_path / "broken.json"
    path.write_text('{"format": "cmrl-scene/1", ')
    with pytest.raises(ValueError, match="not valid JSON"):
        Scene.load(path)
    with pytest.raises(FileNotFoundError):
        Scene.load(tmp_path / "absent.json")


def test_unknown_preset_and_bad_arguments_are_rejected():
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        generate_scene("huge", 3.0, 0)
    with pytest.raises(ConfigError):
        SceneConfig(preset="huge")
    with pytest.raises(ValueError, match="radius_m"):
        generate_scene("nominal", -1.0, 0)
    with pytest.raises(ValueError, match="too small"):
        generate_scene("nominal", 0.01, 0)
    with pytest.raises(ValueError, match="seed"):
        generate_scene("nominal", 3.5, -1)
    # A 9 m body leaves no room for the start: every attempt is unsolvable.
    with pytest.raises(RuntimeError, match="in 2 attempts"):
        generate_scene("nominal", 3.5, 0, body_radius_m=9.0, max_attempts=2)


def test_derive_seed_is_deterministic_and_distinct():
    assert derive_seed(1, "pool", 3) == derive_seed(1, "pool", 3)
    seeds = {derive_seed(0, i) for i in range(200)} | {derive_seed(1), derive_seed("1"), derive_seed(1, 0)}
    assert len(seeds) == 203
    assert all(0 <= s < 2**63 for s in seeds)
    assert derive_seed("nominal") == 237432963111970254  # SHA-256 based: stable across runs and machines
    for bad in ((), (-1,), (1.5,), (2**64,)):
        with pytest.raises(ValueError):
            derive_seed(*bad)


def test_generate_pool_is_reproducible_with_distinct_scenes():
    cfg = dataclasses.replace(Config(), scene=SceneConfig(preset="large"))
    pool = generate_pool(cfg, 4, seed=2)
    assert [s.seed for s in pool] == [derive_seed(2, "scene-pool", i) for i in range(4)]
    assert all(s.preset == "large" and s.radius_m == 4.0 for s in pool)
    assert len({s.to_json_text() for s in pool}) == 4
    assert generate_pool(cfg, 2, seed=2, progress=True) == pool[:2]
    assert generate_scene("large", 4.0, pool[1].seed) == pool[1]


def test_density_range_pool_honours_its_range():
    from cmrl_ti.sim.scene import pool_radii_m

    cfg = dataclasses.replace(Config(), scene=SceneConfig(radius_range_m=(2.0, 4.0)))
    radii = pool_radii_m(cfg, 200, seed=1)
    assert radii.min() >= 2.0 and radii.max() <= 4.0 and radii.min() < 2.2 and radii.max() > 3.8
    assert np.array_equal(pool_radii_m(cfg, 20, seed=1), radii[:20])  # a prefix does not depend on the count
    pool = generate_pool(cfg, 6, seed=1)
    assert [s.radius_m for s in pool] == radii[:6].tolist()
    for s in pool:  # every layout keeps its own spacing
        c = s.cylinders_m[:, :2]
        d = np.hypot(*(c[:, None] - c[None]).transpose(2, 0, 1))[np.triu_indices(len(c), 1)]
        assert d.min() >= s.radius_m - 1e-6
    for scene in (SceneConfig(radius_range_m=None), SceneConfig(radius_m=3.5), SceneConfig(preset="large")):
        radius = 4.0 if scene.preset == "large" else 3.5  # no range, or not the nominal preset: one radius
        assert np.all(pool_radii_m(dataclasses.replace(Config(), scene=scene), 5, seed=1) == radius)
    with pytest.raises(ConfigError, match="radius_range_m"):
        SceneConfig(radius_range_m=(4.0, 2.0))


def test_pole_rows_are_nominal_poles_in_walls_that_keep_the_min_gap_to_everything_else():
    from cmrl_ti.config import PoleRowConfig

    rows = PoleRowConfig(fraction=0.3, length_range_m=(1.0, 5.0), gap_range_m=(0.05, 0.2))
    cfg = dataclasses.replace(Config(), scene=SceneConfig(radius_range_m=(1.6, 4.0)))
    plain, walled = generate_pool(cfg, 4, seed=3), generate_pool(cfg, 4, seed=3, rows=rows)
    assert generate_pool(cfg, 4, seed=3, rows=PoleRowConfig(fraction=0.0)) == plain  # fraction 0: no change
    low, high = scene_preset("nominal").diameter_range_m
    for scene in walled:
        cyl = scene.cylinders_m
        assert np.all((2 * cyl[:, 2] >= low - 1e-12) & (2 * cyl[:, 2] <= high + 1e-12))  # nominal diameters only
        gap = squareform(pdist(cyl[:, :2])) - cyl[:, 2, None] - cyl[None, :, 2]
        np.fill_diagonal(gap, np.inf)
        close = gap < ARENA.min_gap_m
        # pairs closer than the arena's gap only inside a row: a connected group of at least min_poles poles of
        # one diameter on a straight line, neighbours a gap from the row's range apart
        groups, labels = connected_components(close, directed=False)
        sizes = np.bincount(labels, minlength=groups)
        assert (sizes > 1).sum() > 0
        for g in np.flatnonzero(sizes > 1):
            members = np.flatnonzero(labels == g)
            assert len(members) >= rows.min_poles
            assert np.allclose(cyl[members, 2], cyl[members[0], 2])
            centred = cyl[members, :2] - cyl[members, :2].mean(axis=0)
            assert np.linalg.svd(centred, compute_uv=False)[1] < 1e-6  # collinear
            nearest = gap[np.ix_(members, members)].min(axis=1)
            assert np.all((nearest >= 0.05 - 1e-9) & (nearest <= 0.2 + 1e-9))
        assert scene.num_cylinders > 0 and scene.shortest_path_m >= scene.straight_line_m
    assert sum(s.num_cylinders for s in walled) > sum(s.num_cylinders for s in plain)  # a row has several poles
    # scene_share: only that share of the pool gets rows, the rest are the plain layouts
    half = generate_pool(cfg, 12, seed=3, rows=dataclasses.replace(rows, scene_share=0.5))
    plain12 = generate_pool(cfg, 12, seed=3)
    same = [a == b for a, b in zip(half, plain12)]
    assert 0 < sum(same) < 12
    assert generate_pool(cfg, 4, seed=3, rows=dataclasses.replace(rows, scene_share=0.0)) == plain
    with pytest.raises(ConfigError, match="fraction"):
        PoleRowConfig(fraction=1.5)


def test_goal_rows_turn_only_the_cylinders_near_the_goal_area_into_rows():
    from cmrl_ti.config import PoleRowConfig
    from cmrl_ti.sim.scene import _pole_rows

    cfg = dataclasses.replace(Config(), scene=SceneConfig(radius_range_m=(2.0, 2.0)))
    cyl = generate_pool(cfg, 1, seed=5)[0].cylinders_m
    diameters = scene_preset("nominal").diameter_range_m
    rows = PoleRowConfig(goal_fraction=1.0, length_range_m=(3.0, 10.0))
    out = _pole_rows(cyl, rows, diameters, ARENA, np.random.default_rng(0))
    # the band a row centred near the goal area can reach: the area, its margin and half the longest row
    reach = rows.goal_margin_m + 0.5 * rows.length_range_m[1]
    far = lambda c: c[(c[:, 1] < ARENA.goal_min_m[1] - reach) | (c[:, 1] > ARENA.goal_max_m[1] + reach)]
    near = lambda c: c[(c[:, 1] >= ARENA.goal_min_m[1] - rows.goal_margin_m)
                       & (c[:, 1] <= ARENA.goal_max_m[1] + rows.goal_margin_m)]
    assert len(far(cyl)) > 0 and sorted(map(tuple, far(out))) == sorted(map(tuple, far(cyl)))  # untouched
    assert len(near(out)) > 2 * len(near(cyl))  # the cylinders there became rows of several poles
    assert rows.active and not PoleRowConfig().active
    # at most ``fraction`` it changes nothing: the same draws give the same layout
    plain = PoleRowConfig(fraction=0.3)
    assert np.array_equal(_pole_rows(cyl, plain, diameters, ARENA, np.random.default_rng(1)),
                          _pole_rows(cyl, dataclasses.replace(plain, goal_fraction=0.3), diameters, ARENA,
                                     np.random.default_rng(1)))
    with pytest.raises(ConfigError, match="goal_fraction"):
        PoleRowConfig(goal_fraction=-0.1)
    with pytest.raises(ConfigError, match="goal_margin_m"):
        PoleRowConfig(goal_margin_m=-1.0)
