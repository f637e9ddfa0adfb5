"""The Rerun map's frame (north up, east right), its grid and the blueprint's
panels: pure functions of shiphil.recording, no recording written."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shipbase.rows import AUTOPILOT_ROW, EMULATOR_ROW, OFFLINE_ROW
from shiphil.recording import HEALTH_PANELS, health_panels, hull_on_map, map_grid, ned_to_map, nice_step


def rotate_z(v: np.ndarray, q: np.ndarray) -> np.ndarray:
    """v (n, 2) rotated by the quaternion q = (x, y, z, w), as Rerun applies a Transform3D."""
    qv, w = np.asarray(q[:3], float), float(q[3])
    v3 = np.c_[v, np.zeros(len(v))]
    t = 2.0 * np.cross(qv, v3)
    return (v3 + w * t + np.cross(qv, t))[:, :2]


def heading_quaternion(psi: float) -> np.ndarray:
    return np.array([0.0, 0.0, math.sin(psi / 2), math.cos(psi / 2)])


def test_north_is_up_and_east_is_right():
    # Rerun's 2D view: +x right, +y down
    north = ned_to_map(100.0, 0.0)
    east = ned_to_map(0.0, 100.0)
    np.testing.assert_allclose(north, [0.0, -100.0])
    np.testing.assert_allclose(east, [100.0, 0.0])


@pytest.mark.parametrize(("psi_deg", "bow_dir"), [(0, (0, -1)), (90, (1, 0)), (180, (0, 1)), (-90, (-1, 0)),
                                                  (45, (math.sqrt(0.5), -math.sqrt(0.5)))])
def test_the_hull_points_along_the_heading(psi_deg, bow_dir):
    L, B = 32.0, 7.0
    hull = hull_on_map(L, B)
    bow = hull[np.argmax(np.linalg.norm(hull, axis=1) * (np.abs(hull[:, 0]) < 1e-9))]
    np.testing.assert_allclose(bow, [0.0, -L / 2])  # heading 0: bow up (north)
    turned = rotate_z(hull, heading_quaternion(math.radians(psi_deg)))
    # the bow is the point the farthest along the heading, at L/2 from the centre
    far = turned[np.argmax(turned @ np.array(bow_dir))]
    np.testing.assert_allclose(far, 0.5 * L * np.array(bow_dir), atol=1e-9)
    # starboard (body +y) is to the right of the bow: east when heading north
    stbd = rotate_z(ned_to_map([0.0], [B / 2]), heading_quaternion(math.radians(psi_deg)))[0]
    np.testing.assert_allclose(stbd, 0.5 * B * np.array([-bow_dir[1], bow_dir[0]]), atol=1e-9)


def test_grid_covers_the_path_in_round_metres():
    n = np.linspace(0.0, 1500.0, 50)
    e = np.linspace(0.0, 150.0, 50)
    g = map_grid(n, e)
    assert g["step"] in (100.0, 200.0, 500.0)
    xy = np.concatenate(g["strips"])
    pts = ned_to_map(n, e)
    assert xy[:, 0].min() < pts[:, 0].min() and xy[:, 0].max() > pts[:, 0].max()
    assert xy[:, 1].min() < pts[:, 1].min() and xy[:, 1].max() > pts[:, 1].max()
    assert all(float(lab.split()[1]) % g["step"] == 0 for lab in g["labels"])
    assert any(lab.startswith("N ") for lab in g["labels"]) and any(lab.startswith("E ") for lab in g["labels"])
    # a label "N v m" sits on the line of north v: map y = -v
    for (x, y), lab in zip(g["label_xy"], g["labels"]):
        v = float(lab.split()[1])
        assert (y == pytest.approx(-v)) if lab.startswith("N") else (x == pytest.approx(v))
    origin, vec = g["north_arrow"]
    assert vec[0] == 0 and vec[1] < 0  # it points up


@pytest.mark.parametrize(("span", "step"), [(10, 2), (95, 20), (1000, 200), (1670, 500), (3e4, 5000)])
def test_nice_step(span, step):
    assert nice_step(span) == step


UNIT_OF = {f.entity: f.unit for schema in (AUTOPILOT_ROW, EMULATOR_ROW, OFFLINE_ROW) for f in schema.fields if f.entity}


def test_each_health_panel_has_one_kind_of_unit():
    panels = dict(health_panels())
    assert set(panels) == {title for title, _ in HEALTH_PANELS}
    for (title, units) in HEALTH_PANELS:
        assert panels[title], title
        assert {UNIT_OF[e] for e in panels[title]} <= set(units), title
    flags = panels["flags (0/1)"]
    assert {"/control/failsafe", "/actuators/watchdog"} <= set(flags)
    assert "/link/rx_frames" in panels["link counters (cumulative)"]
    assert "/timing/lateness_ms" in panels["latency (ms)"]
    assert panels["compute (us)"] == ["/timing/compute_us"]


def test_no_blueprint_panel_mixes_flags_with_counts():
    import rerun.blueprint as rrb

    from shiphil.recording import blueprint

    views = []

    def walk(node):
        if isinstance(node, rrb.TimeSeriesView):
            views.append(node)
        for child in getattr(node, "contents", []) or []:
            if not isinstance(child, str):
                walk(child)

    walk(blueprint().root_container)
    assert len(views) >= 10
    flag_units, count_units = {"0|1", "0 track|1 turn"}, {"frames", "commands"}
    for v in views:
        units = {UNIT_OF.get(e) for e in v.contents} - {None}
        assert not (units & flag_units and units - flag_units), (v.name, units)
        assert not (units & count_units and units - count_units), (v.name, units)
        assert not ({"ms", "us"} <= units), v.name


def test_progress_feed_writes_the_last_sim_time(tmp_path):
    """--progress-file without a recording: the rows' last time, scaled, in a file."""
    import argparse

    from shiphil.recording import ProgressFeed, add_arguments, from_arguments, read_progress

    path = tmp_path / "progress"
    p = argparse.ArgumentParser()
    add_arguments(p, peer="emulator")
    feed = from_arguments(p.parse_args(["--progress-file", str(path)]))
    assert isinstance(feed, ProgressFeed)
    assert from_arguments(p.parse_args([])) is None
    rows: list = []
    feed.attach(rows, 1, time_scale=1e-6)
    feed.event(0.0, "ignored")
    assert read_progress(path) is None
    rows += [(0.0, 20_000.0), (0.02, 12_340_000.0)]
    feed.close()  # writes once more on close
    assert read_progress(path) == pytest.approx(12.34)
