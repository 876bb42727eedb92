"""``safedrl eval --video DIR``: one MP4 per recorded episode, the same episodes as without it,
and one line for every way it cannot be done."""

import json
import sys

import imageio.v3 as iio
import pytest
from test_cli import run_cli

from safedrl.app import evaluate_decider
from safedrl.errors import UsageError


def test_drone_episodes_become_videos_of_the_same_episodes(capsys, tmp_path):
    folder = tmp_path / "videos"
    code, out, err = run_cli(capsys, "eval", "rule", "drone", "--episodes", "3",
                             "--video-episodes", "2", "--video", str(folder), "--json")
    assert code == 0, err
    summary = json.loads(out)
    files = sorted(folder.glob("*.mp4"))
    assert [f.name for f in files] == ["rule-episode-0.mp4", "rule-episode-1.mp4"]
    assert summary["videos"] == [str(f) for f in files]
    frames = iio.imread(files[0])
    assert frames.ndim == 4 and frames.shape[1:] == (360, 480, 3)
    assert len(frames) >= 30  # the drone world's episodes last 150 decisions at most
    # Rendering watches the episodes; it does not change them.
    plain = evaluate_decider("rule", "drone", episodes=3)
    assert summary["return_mean"] == pytest.approx(plain.summary(0.05)["return_mean"],
                                                   abs=1e-9)


def test_the_arm_records_its_keep_out_disc(tmp_path):
    folder = tmp_path / "arm"
    evaluate_decider("rule", "arm", episodes=1, env_options={"disc_prob": 1.0}, video=folder)
    frame = iio.imread(next(folder.glob("*.mp4")), index=0)
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    red = (r > 100) & (r > 2 * g) & (r > 2 * b)
    assert red.sum() > 50  # the disc, drawn red where the renderer draws it


@pytest.mark.parametrize("argv, message", [
    (["rule", "drone", "--video", "{out}", "--envs", "2"], "--video records the episodes in "
                                                           "this process: use --envs 1"),
    (["rule", "drone", "--video-episodes", "2"], "--video-episodes needs --video DIR"),
    (["rule", "drone", "--episodes", "2", "--video-episodes", "3", "--video", "{out}"],
     "--video-episodes must lie in [1, 2]"),
    (["rule", "highway-batched", "--video", "{out}"], "highway-batched does not render"),
    (["rule", "drone", "--video", "{full}"], "already exists and is not empty"),
])
def test_bad_video_requests_are_one_line(capsys, tmp_path, argv, message):
    out, full = tmp_path / "new", tmp_path / "full"
    full.mkdir()
    (full / "old.mp4").write_text("x")
    argv = [a.format(out=out, full=full) for a in argv]
    code, _, err = run_cli(capsys, "eval", *argv)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_a_missing_extra_says_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "moviepy", None)  # import moviepy now fails
    with pytest.raises(UsageError, match=r"pip install 'safedrl\[video\]'"):
        evaluate_decider("rule", "drone", episodes=1, video=tmp_path / "v")
