"""Recorded episodes: the file format round trip, and the pictures drawn from them."""

from __future__ import annotations

import io
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from PIL import Image

from sim import preset
from sim.episode import load_episode, save_episode
from sim.evaluation import RandomPolicy, SlotPolicy, evaluate
from sim.render import snapshot_rgb, trajectory_picture
from sim.world import World


@pytest.fixture(scope="module")
def recordings():
    spec = preset("containment-8")
    result, recs = evaluate(SlotPolicy(spec), spec, 4, record=2)
    return result, recs


def test_episode_file_round_trips_compactly(recordings) -> None:
    result, recs = recordings
    for rec, steps, ok in zip(recs, result.steps, result.success):
        blob = save_episode(rec)
        back = load_episode(blob)
        assert back.spec == rec.spec and back.success == rec.success == ok
        assert len(back.pos) == steps + 1 and np.array_equal(back.actions, rec.actions)
        assert np.abs(back.pos - rec.pos).max() <= 0.0005 + 1e-12  # whole millimetres
        np.testing.assert_allclose(back.landmarks, rec.landmarks, atol=1e-6)
        np.testing.assert_allclose(back.slots, rec.slots, atol=1e-6)
        assert len(blob) < 200 * len(back.pos)  # a few bytes per agent-step
    with pytest.raises(ValueError, match="cogrl-episode"):
        buf = io.BytesIO()
        np.savez(buf, something=np.zeros(3))
        load_episode(buf.getvalue())


def test_scripted_controller_reaches_the_slots(recordings) -> None:
    result, recs = recordings
    assert result.success_rate >= 50 and recs[0].success == result.success[0]
    assert result.mean_steps < 80


def test_pictures_show_every_agent(recordings) -> None:
    rec = recordings[1][0]
    png = Image.open(io.BytesIO(trajectory_picture(rec, "png")))
    assert png.format == "PNG" and min(png.size) >= 400
    pixels = np.asarray(png.convert("RGB")).reshape(-1, 3)
    assert len(np.unique(pixels, axis=0)) > rec.spec.n_agents  # a colour per agent, and more
    root = ET.fromstring(trajectory_picture(rec, "svg"))
    assert root.tag.endswith("svg")
    with pytest.raises(ValueError):
        trajectory_picture(rec, "gif")


def test_failed_random_episode_draws_too() -> None:
    spec = preset("formation-15-6m", max_steps=10)
    result, (rec,) = evaluate(RandomPolicy(spec.n_agents), spec, 1, record=1)
    assert not rec.success and len(rec.pos) == 11
    assert trajectory_picture(rec, "png").startswith(b"\x89PNG")


def test_snapshot_is_an_rgb_image() -> None:
    spec = preset("formation-5")
    world = World(spec, 2, seed=0)
    img = snapshot_rgb(spec, world.state, world._slots, env=1)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.std() > 0
