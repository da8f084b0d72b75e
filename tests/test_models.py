"""The two models, their checkpoints, training (resume, determinism) and the two commands."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from inttrajsim.cli import main
from inttrajsim.dataset import partner_futures, recording_exemplars
from inttrajsim.errors import InputError
from inttrajsim.features import SIGNAL_CLASSES
from inttrajsim.open_loop import exemplar_tensors, gather
from inttrajsim.models import (FRAMES, MODELS, IntTrajSim, ModelConfig, build_model, rotate,
                               route_rotation, to_batch, to_route_frame)
from inttrajsim.recording import Recording, write_recording
from inttrajsim.checkpoint import (LAST_NAME, default_config, load_checkpoint,
                                   read_checkpoint, save_checkpoint)
from inttrajsim.scales import SCALES
from inttrajsim.train import train

#: A small model for the tests that train: the architecture of docs/DESIGN.md at width 32.
TINY = dict(hidden=32, future_hidden=16)


@pytest.fixture(scope="module")
def tensors(short_recording, imap):
    return exemplar_tensors(recording_exemplars(short_recording, imap).arrays)


@pytest.fixture(scope="module")
def batch(tensors):
    """64 exemplars spread over the recording, some with neighbours, some without."""
    n = len(tensors["history"])
    return gather(tensors, np.linspace(0, n - 1, 64).astype(int), torch.device("cpu"))


@pytest.fixture(scope="module")
def recordings(short_recording, tmp_path_factory):
    """The short recording as a training folder, and its first 100 s as an evaluation one."""
    frame = short_recording.frame
    root = tmp_path_factory.mktemp("recordings")
    write_recording(short_recording, root / "train")
    early = frame[frame["step"] < frame["step"].min() + 1000]
    write_recording(Recording(early, short_recording.meta), root / "eval")
    return root


def make(name, seed=0, **kw):
    torch.manual_seed(seed)
    return build_model(ModelConfig(model=name, **kw)).eval()


def test_the_bfloat16_probe_picks_a_precision_that_trains_and_leaves_torchs_random_state(batch):
    """bfloat16 autocast only where this machine's LSTM runs under it (oneDNN's needs AVX-512):
    asking for it never breaks training, float32 stays float32, and the probe does not move a
    seeded run's random numbers."""
    from inttrajsim.models import bfloat16_lstm_runs, encoder_precision_used

    bfloat16_lstm_runs.cache_clear()
    torch.manual_seed(5)
    expected = torch.rand(4)
    torch.manual_seed(5)
    runs = bfloat16_lstm_runs("cpu")
    assert torch.equal(torch.rand(4), expected)
    cpu = torch.device("cpu")
    assert encoder_precision_used("bfloat16", cpu) == ("bfloat16" if runs else "float32")
    assert encoder_precision_used("float32", cpu) == "float32"
    with pytest.raises(ValueError, match="encoder precision"):
        encoder_precision_used("float16", cpu)
    model = make("inttrajsim").train()
    loss, _ = model.loss(batch, beta=1.0, generator=torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_forward_shapes_and_mixture_weights(name, batch):
    model = make(name)
    b = len(batch["history"])
    with torch.no_grad():
        mix = model.mixture(batch)
        assert mix.log_pi.shape == (b, 25)
        assert mix.mean.shape == mix.log_sigma.shape == (b, 25, 20, 2)
        assert mix.rho.shape == (b, 25, 20)
        torch.testing.assert_close(mix.log_pi.exp().sum(-1), torch.ones(b))
        assert (mix.rho.abs() < 1).all() and torch.isfinite(mix.log_prob(batch["future"])).all()
        most = model.most_likely(batch)
        assert most.shape == (b, 20, 2)
        torch.testing.assert_close(most, mix.most_likely(), atol=1e-5, rtol=0)
        assert model.sample_mode(batch, torch.rand(b)).shape == (b, 20, 2)
    loss, stats = model.train().loss(batch, beta=0.5, generator=torch.Generator().manual_seed(0))
    assert loss.shape == () and torch.isfinite(loss) and stats["kl"] >= 0


def test_masked_keys_get_no_attention_weight(batch):
    model = make("inttrajsim")
    with torch.no_grad():
        _, weights = model.encode_with_attention(batch)
    mask = torch.cat([batch["neighbour_mask"], batch["lane_mask"],
                      batch["signal_mask"][:, None]], 1)
    assert weights.shape == (len(mask), 4, 5)
    assert (~mask).any() and mask.any()
    assert (weights.permute(0, 2, 1)[~mask] == 0).all()
    torch.testing.assert_close(weights.sum(-1), torch.ones(len(mask), 4))
    none = {**batch, **{k: torch.zeros_like(batch[k]) for k in
                        ("neighbour_mask", "lane_mask", "signal_mask")}}
    with torch.no_grad():
        assert (model.encode_with_attention(none)[1] == 0).all()


@pytest.mark.parametrize("name", sorted(MODELS))
def test_masked_neighbours_are_no_vehicles(name, batch):
    """Whatever a masked neighbour slot holds, the prediction is the same."""
    model = make(name)
    garbage = torch.randn_like(batch["neighbours"]) * 50
    absent = ~batch["neighbour_mask"]
    assert absent.any()
    noisy = {**batch, "neighbours": torch.where(absent[..., None, None], garbage,
                                                batch["neighbours"])}
    with torch.no_grad():
        torch.testing.assert_close(model.most_likely(noisy), model.most_likely(batch))


@pytest.mark.parametrize("name", sorted(MODELS))
def test_overfits_one_small_batch(name, batch):
    torch.manual_seed(0)
    model = build_model(ModelConfig(model=name, **TINY))
    small = {k: v[:16] for k, v in batch.items()}
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    noise = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(300):
        loss, _ = model.loss(small, beta=1.0, generator=noise)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    start, end = losses[0], np.mean(losses[-10:])
    assert end < start - 0.5 * abs(start) and end < start - 100, (start, end)


def test_checkpoint_roundtrip_and_clear_errors(batch, tmp_path):
    model = make("inttrajsim")
    config = default_config("inttrajsim", "ci", seed=0)
    path = tmp_path / "best.pt"
    save_checkpoint(path, model, config, "sha", 1, [{"epoch": 1, "val_nll": 0.0}], None)
    loaded, ckpt = load_checkpoint(path, expected_model="inttrajsim")
    assert ckpt["epoch"] == 1 and ckpt["data_sha256"] == "sha" and ckpt["model"] == "inttrajsim"
    with torch.no_grad():
        torch.testing.assert_close(loaded.most_likely(batch), model.most_likely(batch),
                                   atol=0, rtol=0)
        a, b = loaded.mixture(batch), model.mixture(batch)
        torch.testing.assert_close(a.mean, b.mean, atol=0, rtol=0)

    with pytest.raises(InputError, match="of model 'inttrajsim', not 'earlier'"):
        load_checkpoint(path, expected_model="earlier")
    with pytest.raises(InputError, match="no checkpoint at"):
        load_checkpoint(tmp_path / "missing.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError, match="truncated, corrupted"):
        load_checkpoint(truncated)
    old = torch.load(path, weights_only=True)
    old["feature_version"] = -1
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(InputError, match="feature version -1"):
        load_checkpoint(tmp_path / "old.pt")


def test_training_is_seeded_and_resumes_exactly(recordings, tmp_path, monkeypatch):
    monkeypatch.setenv("INTTRAJSIM_CACHE", str(tmp_path / "cache"))
    config = default_config("earlier", "ci", seed=3, epochs=2, exemplars_per_epoch=1024,
                            batch_size=128, val_exemplars=256,
                            model_config=ModelConfig(model="earlier", **TINY))
    straight = train(config, recordings / "train", tmp_path / "straight", "cpu", progress=False)
    assert straight["epoch"] == 2 and np.isfinite(straight["val_nll"])
    for name in ("best.pt", "last.pt", "metrics.csv", "config.json"):
        assert (tmp_path / "straight" / name).exists()

    train(dataclasses.replace(config, epochs=1), recordings / "train", tmp_path / "split", "cpu",
          progress=False)
    with pytest.raises(InputError, match="already holds a training run"):
        train(config, recordings / "train", tmp_path / "split", "cpu", progress=False)
    resumed = train(config, recordings / "train", tmp_path / "split", "cpu",
                    resume=tmp_path / "split" / LAST_NAME, progress=False)
    assert resumed["val_nll"] == straight["val_nll"]
    a = read_checkpoint(tmp_path / "straight" / LAST_NAME)["state_dict"]
    b = read_checkpoint(tmp_path / "split" / LAST_NAME)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(InputError, match="not 'inttrajsim'"):
        train(dataclasses.replace(config, model=ModelConfig(model="inttrajsim")),
              recordings / "train", tmp_path / "split", "cpu",
              resume=tmp_path / "split" / LAST_NAME, progress=False)


def test_train_and_evaluate_commands(recordings, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("INTTRAJSIM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    code = main(["train", "--model", "inttrajsim", "--scale", "ci", "--data",
                 str(recordings / "train"), "--epochs", "1", "--exemplars-per-epoch", "256",
                 "--device", "cpu", "--out", str(out), "--quiet"])
    assert code == 0 and (out / "best.pt").exists()
    assert "trained for 1 epochs" in capsys.readouterr().out
    model, _ = load_checkpoint(out / "best.pt", "inttrajsim")
    assert isinstance(model, IntTrajSim)

    code = main(["evaluate-open-loop", "--checkpoint", str(out / "best.pt"), "--data",
                 str(recordings / "eval"), "--out", str(tmp_path / "eval"), "--quiet"])
    assert code == 0
    import pandas as pd

    table = pd.read_csv(tmp_path / "eval" / "open_loop.csv")
    assert table["predictor"].tolist() == ["constant-velocity", "inttrajsim"]
    assert (table["min_ade_25"] <= table["ade"] + 1e-4).all()
    assert (table["ade"] < table["fde"]).all() and table["nll"].isna().tolist() == [True, False]
    capsys.readouterr()

    for argv, message in [
        (["train", "--model", "transformer", "--scale", "ci", "--data",
          str(recordings / "train"), "--out", str(tmp_path / "x")], "unknown model"),
        (["train", "--model", "earlier", "--scale", "ci", "--data", str(tmp_path / "nowhere"),
          "--out", str(tmp_path / "x")], "no training recording"),
        (["evaluate-open-loop", "--checkpoint", str(tmp_path / "nope.pt"), "--data",
          str(recordings / "eval"), "--out", str(tmp_path / "x")], "no checkpoint at"),
    ]:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and message in err


def test_to_batch_takes_the_builders_output(imap):
    from inttrajsim.features import FeatureMap, Scene, WINDOW, build_features

    fmap = FeatureMap.from_map(imap)
    positions = np.stack([np.c_[np.linspace(-45, -40, WINDOW), np.full(WINDOW, -8.0)]])
    scene = Scene.single(positions, np.ones((1, WINDOW), bool),
                         imap.movement_code(["EB"], ["T"]), np.array([8]), np.array([False]),
                         "G" * imap.n_links)
    model = make("inttrajsim")
    with torch.no_grad():
        nxt = model.most_likely(to_batch(build_features(fmap, scene)))
    assert nxt.shape == (1, 20, 2) and torch.isfinite(nxt).all()


def test_model_driver_sees_what_training_saw(short_recording, imap, tmp_path):
    """No train/serve skew: the closed loop's driver, shown the Recording step by step as the
    loop shows it the live scene, builds exactly the training exemplars' features."""
    from types import SimpleNamespace

    from inttrajsim.features import WINDOW, Approaching
    from inttrajsim.model_driver import ModelDriver
    from inttrajsim.recording import states_at

    frame = short_recording.frame
    path = tmp_path / "best.pt"
    save_checkpoint(path, make("inttrajsim"), default_config("inttrajsim", "ci"), "sha", 1,
                    [], None)
    driver = ModelDriver(path, imap, "inttrajsim")
    assert driver.history_steps == WINDOW and len(driver.checkpoint_sha256) == 64

    steps = np.arange(frame["step"].min(), frame["step"].min() + 900)
    ids = np.array(sorted(frame["vehicle_id"].unique()))
    grid = np.full((len(ids), steps[-1] + 1, 2), np.nan)
    heading = np.zeros((len(ids), steps[-1] + 1))
    part = frame[frame["step"] <= steps[-1]]
    v = np.searchsorted(ids, part["vehicle_id"])
    grid[v, part["step"]] = part[["x", "y"]].to_numpy()
    heading[v, part["step"]] = part["heading"]
    movement = frame.groupby("vehicle_id")[["approach", "maneuver"]].first().loc[ids]
    codes = imap.movement_code(movement["approach"].to_numpy(), movement["maneuver"].to_numpy())
    far = short_recording.approaching
    for step in steps:
        present = np.flatnonzero(np.isfinite(grid[:, step, 0]))
        window = grid[present, step - WINDOW + 1:step + 1]
        state = "".join(states_at(short_recording.timeline, [step])[0])
        now = far[far["step"] == step]  # as the loop shows them (test_closed_loop checks it)
        scene = SimpleNamespace(
            step=step, signal_state=state,
            vehicle_ids=tuple(ids[present]), movement=codes[present], history=window,
            heading=heading[present, step],
            controlled=np.isfinite(window[:, -20:, 0]).all(axis=1),
            approaching=Approaching.single(
                now[["x", "y"]].to_numpy(), now["speed"].to_numpy(),
                imap.movement_code(now["approach"].to_numpy(), now["maneuver"].to_numpy()),
                state))
        if step < steps[-1]:
            driver.features(scene)
    feats, current = driver.features(scene)
    ex = recording_exemplars(short_recording, imap)
    here = np.flatnonzero(ex.arrays["step"] == steps[-1])
    names = np.asarray(ex.meta["vehicle_ids"])[ex.arrays["vehicle"][here]]
    controlled = np.array(scene.vehicle_ids)[scene.controlled]
    assert len(here) >= 3 and set(names) <= set(controlled)
    rows = np.searchsorted(controlled, names)
    for name in feats.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(feats, name)[rows], ex.arrays[name][here],
                                      err_msg=name)
    nxt = driver.predict(scene)  # the same step again: link tracking is idempotent
    assert nxt.shape == (len(controlled), 2) and np.isfinite(nxt).all()
    assert np.abs(nxt - current).max() < 5.0  # one 0.1 s step, even from untrained weights


@pytest.mark.parametrize("name", sorted(MODELS))
def test_decoding_one_step_is_the_first_step_of_the_full_future(name, batch):
    """The closed loop decodes only the first step; it must be the full decode's first step."""
    model = make(name)
    with torch.no_grad():
        full, first = model.most_likely(batch), model.most_likely(batch, steps=1)
        sampled = model.sample_mode(batch, torch.rand(len(full), generator=torch.Generator()
                                                      .manual_seed(3)), steps=1)
    assert first.shape == sampled.shape == (len(full), 1, 2)
    torch.testing.assert_close(first[:, 0], full[:, 0])
    assert torch.isfinite(sampled).all()


@pytest.mark.parametrize("name", sorted(MODELS))
@pytest.mark.parametrize("sample", [False, True], ids=["most-likely", "sample"])
@pytest.mark.parametrize("frame", FRAMES)
@pytest.mark.parametrize("steps", [1, 5])
def test_the_loops_onnx_graph_computes_what_the_pytorch_model_does(name, sample, frame, steps,
                                                                   batch):
    """The closed loop runs the model's plan (its first step, or the first ``steps``) in ONNX
    Runtime: the same numbers as the PyTorch methods, for every batch size, with or without any
    neighbour in the batch."""
    from inttrajsim.model_driver import SAMPLING, OnnxPlan

    model = make(name, frame=frame)
    graph = OnnxPlan(model, SAMPLING if sample else None, threads=1, steps=steps)
    rng = np.random.default_rng(0)
    no_neighbours = np.flatnonzero(~batch["neighbour_mask"].any(1).numpy())
    assert len(no_neighbours) >= 2
    for rows in (np.arange(1), np.arange(37), np.arange(64), no_neighbours):
        part = {k: v[rows] for k, v in batch.items() if k != "future"}
        arrays = {k: v.numpy() for k, v in part.items()}
        with torch.no_grad():
            if sample:
                arrays["uniform"] = rng.random(len(rows), dtype=np.float32)
                expected = model.sample_mode(part, torch.from_numpy(arrays["uniform"]), steps,
                                             SAMPLING.temperature, SAMPLING.top_k)
            else:
                expected = model.most_likely(part, steps=steps)
        assert graph(arrays).shape == (len(rows), steps, 2)
        np.testing.assert_allclose(graph(arrays), expected.numpy(), atol=1e-5, rtol=0)


@pytest.mark.parametrize("sample", [False, True], ids=["most-likely", "sample"])
def test_a_call_without_foes_runs_the_foe_free_graph_to_the_same_numbers(sample, batch):
    """A model that reads foes has a second graph without the foe encoder: a call in which no
    row shows a foe runs it, and gets the full graph's numbers bit for bit (and the PyTorch
    model's); a call with a foe runs the full graph."""
    from inttrajsim.model_driver import SAMPLING, OnnxPlan

    model = make("inttrajsim", frame="route", foes=True)
    with torch.no_grad():  # trained foe weights: the projection starts at zero
        for parameter in model.foe_projection.parameters():
            parameter.normal_(0.0, 0.1)
    graph = OnnxPlan(model, SAMPLING if sample else None, threads=1, steps=5)
    assert set(graph.sessions) == {False, True}
    assert not {"foes", "foe_mask", "foe_step_mask"} & set(graph.inputs[True])
    arrays = {k: v.numpy() for k, v in batch.items() if k != "future"}
    shown = arrays["foe_mask"].any(1)
    assert shown.any() and (~shown).sum() >= 2
    arrays["uniform"] = np.random.default_rng(0).random(len(shown), dtype=np.float32)
    alone = {k: v[~shown] for k, v in arrays.items()}
    full = graph.sessions[False].run(None, {k: alone[k] for k in graph.inputs[False]})[0]
    np.testing.assert_array_equal(graph(alone), full)
    ran = []
    for skip, session in graph.sessions.items():
        session.run = lambda *a, skip=skip, run=session.run: ran.append(skip) or run(*a)
    graph(alone), graph(arrays)
    assert ran == [True, False]
    with torch.no_grad():
        part = {k: torch.from_numpy(v) for k, v in alone.items()}
        expected = (model.sample_mode(part, part["uniform"], 5, SAMPLING.temperature,
                                      SAMPLING.top_k) if sample
                    else model.most_likely(part, steps=5))
    np.testing.assert_allclose(full, expected.numpy(), atol=1e-5, rtol=0)


def test_a_driver_with_plans_drives_each_plan_then_plans_again(imap, tmp_path):
    """``replan_steps`` N: the model is asked once per N steps for each vehicle, and the
    vehicle drives that plan's positions; N = 1 is the paper's loop; bad N is refused."""
    from inttrajsim.driver_base import LiveScene
    from inttrajsim.errors import InputError
    from inttrajsim.drivers import make_driver
    from inttrajsim.model_driver import ModelDriver

    path = tmp_path / "best.pt"
    save_checkpoint(path, make("inttrajsim"), default_config("inttrajsim", "ci"), "sha", 1,
                    [], None)
    link = imap.movements[("EB", "T")][0]
    line = imap.links[link].centre_line
    movement = imap.movement_code(np.array(["EB"]), np.array(["T"]))
    for n in (1, 4):
        driver = ModelDriver(path, imap, "inttrajsim", replan_steps=n)
        calls = []
        plan = driver.plan
        driver.plan = lambda arrays, plan=plan: calls.append(1) or plan(arrays)
        history = line.point_at(100.0 - 1.0 * np.arange(driver.history_steps)[::-1])[None]
        driven = []
        for k in range(8):
            scene = LiveScene(step=k, signal_state="G" * imap.n_links, vehicle_ids=("a",),
                              movement=movement, history=history.copy(),
                              heading=np.zeros(1), controlled=np.array([True]))
            if k % n == 0:
                feats, current = driver.features(scene)
                expected = current + plan(feats.arrays())[0]
            nxt = driver.predict(scene)
            np.testing.assert_allclose(nxt[0], expected[k % n], atol=1e-5)
            driven.append(nxt[0])
            history = np.concatenate([history[:, 1:], nxt[None]], axis=1)
        assert len(calls) == 8 // n
        assert driver.settings.get("replan_steps", 1) == n
    for bad in (0, 21, 2.5, True):
        with pytest.raises(InputError, match="replan steps"):
            ModelDriver(path, imap, "inttrajsim", replan_steps=bad)
    with pytest.raises(InputError, match="makes no plan"):
        make_driver("sumo", replan_steps=5)


@pytest.mark.parametrize("temperature, top_k", [(1.0, None), (0.5, None), (1.0, 3),
                                                (2.0, 5)])
def test_sampled_modes_follow_the_tempered_prior(batch, temperature, top_k):
    """Inverse-CDF mode choice: over evenly spread uniforms, each mode is drawn as often as
    p(z|x)^(1/T), renormalised over the top K modes, says, and a draw is its mode's mean."""
    model = make("inttrajsim")
    with torch.no_grad():
        h_enc = model.h_enc(batch)[:3]
        logits = model.latent.prior_log_probs(h_enc).double() / temperature
        if top_k is not None:
            kth = logits.sort(-1, descending=True).values[:, top_k - 1:top_k]
            logits = logits.masked_fill(logits < kth, -np.inf)
        expected = torch.softmax(logits, -1)
        means = model.mixture(batch).mean[:3, :, :1]  # (3, K, 1, 2) the modes' first steps
        draws = 4000
        uniform = (torch.arange(draws) + 0.5) / draws
        rows = h_enc.repeat_interleave(draws, 0)
        got = model.latent.sample_mode(rows, uniform.repeat(3), 1, temperature, top_k)
    got = got.view(3, draws, 1, 2)
    mode = (got[:, :, None] - means[:, None]).abs().sum((-1, -2)).argmin(-1)  # (3, draws)
    assert ((got - means[torch.arange(3)[:, None], mode]).abs() < 1e-5).all()
    freq = torch.stack([torch.bincount(m, minlength=25) for m in mode]).double() / draws
    torch.testing.assert_close(freq, expected, atol=1.0 / draws + 1e-6, rtol=0)
    if top_k is not None:
        assert ((freq > 0).sum(-1) <= top_k).all()


def test_sampling_settings_are_checked():
    from inttrajsim.errors import InputError
    from inttrajsim.model_driver import Sampling

    for bad in ({"temperature": 0.0}, {"temperature": float("nan")}, {"top_k": 0}):
        with pytest.raises(InputError, match="sampling"):
            Sampling(**bad)


def test_training_on_two_recordings_validates_on_the_first(recordings, tmp_path, monkeypatch):
    """`train --data A --data B`: both train, A alone validates; the data hash names both."""
    import json

    from inttrajsim.dataset import load_exemplars, time_split

    monkeypatch.setenv("INTTRAJSIM_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    code = main(["train", "--model", "earlier", "--scale", "ci", "--data",
                 str(recordings / "train"), "--data", str(recordings / "eval"), "--epochs", "1",
                 "--exemplars-per-epoch", "128", "--threads", "1", "--out", str(out), "--quiet"])
    assert code == 0
    config = json.loads((out / "config.json").read_text())
    first, second = (load_exemplars(recordings / part, progress=False)
                     for part in ("train", "eval"))
    assert config["data_sha256"] == (f"{first.meta['parquet_sha256']}+"
                                     f"{second.meta['parquet_sha256']}")
    assert config["threads"] == 1
    train_first, val_first = time_split(first.arrays["step"])
    train_second, _ = time_split(second.arrays["step"])
    assert config["train_exemplars"] == len(train_first) + len(train_second)
    assert config["val_exemplars"] == min(len(val_first),
                                          SCALES["ci"].training["val_exemplars"])


def test_the_route_frame_turns_all_pairs_at_once_as_pair_by_pair(batch):
    """The route frame turns every (x, y) pair of a feature in one go, with the same arithmetic
    as :func:`rotate` pair by pair (bit for bit: the loop's rollouts stay as they were), and
    turns each lane vector's direction (stored as sin, cos) by the frame's angle."""
    rotation = route_rotation(batch)
    framed = to_route_frame(batch, rotation)
    for key, pairs in (("history", 3), ("neighbours", 3), ("foes", 3), ("signal", 2)):
        x = batch[key]
        expected = torch.cat([*(rotate(x[..., 2 * i:2 * i + 2], rotation) for i in range(pairs)),
                              x[..., 2 * pairs:]], -1)
        assert torch.equal(framed[key], expected), key
    lanes, turned = batch["lanes"], framed["lanes"]
    assert torch.equal(turned[..., :3], torch.cat([rotate(lanes[..., :2], rotation),
                                                   lanes[..., 2:3]], -1))
    frame_angle = torch.atan2(rotation[:, 1], rotation[:, 0]).view(-1, 1, 1)
    angle = torch.atan2(lanes[..., 3], lanes[..., 4]) - frame_angle
    torch.testing.assert_close(turned[..., 3:], torch.stack([angle.sin(), angle.cos()], -1)
                               * torch.linalg.vector_norm(lanes[..., 3:], dim=-1, keepdim=True))


def _rotated_scene(batch, angle):
    """The whole batch turned rigidly by ``angle`` about each actor (its absolute position about
    the junction centre): every vector of the features and the target."""
    rotation = torch.tensor([[np.cos(-angle), np.sin(-angle)]]).float().expand(len(batch["history"]), 2)
    turn = lambda xy: rotate(xy, rotation)  # noqa: E731  (frame at -angle: world turned +angle)
    out = dict(batch)
    for key, pairs in (("history", 3), ("neighbours", 3), ("signal", 2)):
        x = batch[key]
        out[key] = torch.cat([*(turn(x[..., 2 * i:2 * i + 2]) for i in range(pairs)),
                              x[..., 2 * pairs:]], -1)
    lanes = batch["lanes"]
    direction = turn(torch.stack([lanes[..., 4], lanes[..., 3]], -1))  # cos, sin
    out["lanes"] = torch.cat([turn(lanes[..., :2]), lanes[..., 2:3], direction[..., 1:],
                              direction[..., :1]], -1)
    out["position"] = torch.cat([turn(batch["position"][:, :2]), turn(batch["position"][:, 2:])], -1)
    out["future"] = turn(batch["future"])
    return out, turn


def test_the_route_frame_makes_predictions_turn_with_the_scene(batch):
    """Known answer: in the route frame IntTrajSim (which has no absolute input) predicts the
    same motion for a scene turned by any angle, turned by that angle; its likelihood of the
    turned future is the same. In world axes it does not (the issue-11 bias)."""
    for frame, equivariant in (("route", True), ("world", False)):
        model = make("inttrajsim", frame=frame)
        turned, turn = _rotated_scene(batch, 0.7)
        with torch.no_grad():
            a, b = turn(model.most_likely(batch)), model.most_likely(turned)
            nll_a = model.mixture(batch).log_prob(batch["future"])
            nll_b = model.mixture(turned).log_prob(turned["future"])
        close = torch.allclose(a, b, atol=1e-4) and torch.allclose(nll_a, nll_b, atol=1e-3)
        assert close == equivariant, frame


def test_history_perturbation_moves_every_relative_input_consistently(batch):
    """Share 0 is the identity. Share 1: a standing actor's perturbed history creeps and ends
    where it is, the rest unchanged; any other actor is offset sideways by the same d in every
    relative input (-d), its absolute position (+d), and its target comes back to SUMO's
    future over the horizon (the last step -d), the first history step keeping its place."""
    from inttrajsim.perturbation import perturb

    gen = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    assert perturb(batch, 0.0, gen()) is batch
    out = perturb(batch, 1.0, gen())
    again = perturb(batch, 1.0, gen())
    assert all(torch.equal(out[k], again[k]) for k in out)
    speed = torch.linalg.vector_norm(batch["history"][:, 10:, 2:4], dim=-1).amax(-1)
    standing = (speed < 0.1) & batch["history_mask"].all(-1)
    moving = ~standing
    assert standing.any() and moving.any()
    torch.testing.assert_close(out["history"][:, -1, :2], batch["history"][:, -1, :2])
    torch.testing.assert_close(out["future"][standing], batch["future"][standing])
    creep = out["history"][standing, 0, :2] - batch["history"][standing, 0, :2]
    assert (torch.linalg.vector_norm(creep, dim=-1) <= 0.4 * 1.9 + 1e-5).all()
    d = out["position"][:, :2] - batch["position"][:, :2]
    assert (d[standing] == 0).all() and (torch.linalg.vector_norm(d[moving], dim=-1) > 0).any()
    torch.testing.assert_close(out["future"][:, -1] - batch["future"][:, -1], -d)
    lanes = batch["lane_mask"][:, 0]
    torch.testing.assert_close((out["lanes"] - batch["lanes"])[lanes, 0, 0, :2], -d[lanes])
    full = batch["history_mask"].all(-1)
    torch.testing.assert_close(out["history"][full & moving, 0, :2],
                               batch["history"][full & moving, 0, :2] - d[full & moving],
                               atol=1e-5, rtol=0)
    # Sideways means sideways: d is normal to the route direction.
    from inttrajsim.models import route_rotation
    along = (d * route_rotation(batch)).sum(-1)
    assert along.abs().max() < 1e-5


def test_the_sigma_floor_bounds_every_step(batch):
    """Each step's standard deviation is at least the 1 cm floor."""
    import math

    from inttrajsim.models import SIGMA_FLOOR_M

    with torch.no_grad():
        log_sigma = make("inttrajsim").mixture(batch).log_sigma
    assert float(log_sigma.min()) >= math.log(SIGMA_FLOOR_M) - 1e-6


def test_configs_of_older_checkpoints_load_and_removed_options_are_refused_unless_neutral():
    """An older config (no drop_forced_stops key, the removed options at the values that made
    them do nothing) loads with today's defaults; a removed option at another value, an
    unknown key, or options that contradict each other are refused."""
    from inttrajsim.checkpoint import REMOVED_MODEL_OPTIONS, REMOVED_OPTIONS, TrainConfig

    old = default_config("inttrajsim", "ci").to_dict()
    del old["drop_forced_stops"]
    old.update(REMOVED_OPTIONS)
    old["model"].update(REMOVED_MODEL_OPTIONS)
    config = TrainConfig.from_dict(old)
    assert not config.drop_forced_stops and config.penalty_weights == (0.0, 0.0, 0.0, 0.0)
    for key, value in (("leader_weight", 30.0), ("braking_limit", 4.0),
                       ("creep_min_speed", 0.001), ("braking_leader_repeats", 10)):
        with pytest.raises(ValueError, match=f"removed option {key}"):
            TrainConfig.from_dict({**old, key: value})
    with pytest.raises(ValueError, match="removed option sigma_floor_m"):
        TrainConfig.from_dict({**old, "model": {**old["model"], "sigma_floor_m": 0.001}})
    with pytest.raises(TypeError):
        TrainConfig.from_dict({**old, "bogus": 1})
    with pytest.raises(ValueError, match="route frame"):
        TrainConfig.from_dict({**old, "braking_weight": 30.0})
    with pytest.raises(ValueError, match="--permissive-foe-repeats 0"):
        TrainConfig.from_dict({**old, "permissive_foe_repeats": 0})


@pytest.mark.parametrize("bad, message", [
    (dict(model="bogus"), "model 'bogus'"), (dict(heads=0), "heads 0"),
    (dict(hidden=130), "not divisible"), (dict(encoder_precision="fp8"), "encoder_precision"),
    (dict(horizon=40), "horizon 40"), (dict(frame="polar"), "frame 'polar'")])
def test_an_architecture_is_checked_as_a_whole_before_any_model_is_built(bad, message):
    with pytest.raises(ValueError, match=message):
        ModelConfig(**bad)


def test_the_kinematic_penalty_counts_backward_millimetres_and_braking_beyond_sumos(batch):
    """Known answers: 1 mm back a step for 2 s costs 20; stopping from 10 m/s within one
    step brakes at 100 m/s^2, 95.5 beyond the limit; steady driving costs nothing. The loss
    takes it only in the route frame, and SUMO's own futures cost almost nothing."""
    from inttrajsim.constants import SUMO_DECEL as FEASIBLE_DECEL
    from inttrajsim.penalties import RulePenalty, kinematic_penalty

    creep = -torch.arange(1, 21.0).view(1, 20, 1) * 1e-3 * torch.tensor([1.0, 0.0])
    assert kinematic_penalty(creep, torch.zeros(1, 2)).tolist() == [[pytest.approx(20.0), 0, 0, 0]]
    stop = kinematic_penalty(torch.zeros(1, 20, 2), torch.tensor([[10.0, 0.0]]))
    assert stop.tolist() == [[0.0, pytest.approx(100.0 - FEASIBLE_DECEL, rel=1e-4), 0.0, 0.0]]
    # Braking at SUMO's 4.5 m/s^2 from 10 m/s for 2 s: nothing beyond SUMO's limit; at 5.5
    # for 1 s, then steady at 4.5 m/s: 1 m/s^2 beyond it in each of the 10 braking steps.
    speeds = 10.0 - FEASIBLE_DECEL * 0.1 * torch.arange(1, 21.0)
    braking = (torch.cumsum(speeds * 0.1, 0).view(1, 20, 1) * torch.tensor([1.0, 0.0]))
    assert float(kinematic_penalty(braking, torch.tensor([[10.0, 0.0]]))[0, 1]) < 1e-3
    harder = torch.cat([10.0 - 0.55 * torch.arange(1, 11.0), torch.full((10,), 4.5)])
    harder = torch.cumsum(harder * 0.1, 0).view(1, 20, 1) * torch.tensor([1.0, 0.0])
    assert float(kinematic_penalty(harder, torch.tensor([[10.0, 0.0]]))[0, 1]) == (
        pytest.approx(10 * 1.0, rel=1e-3))
    steady = torch.arange(1, 21.0).view(1, 20, 1) * torch.tensor([1.0, 0.0])
    assert kinematic_penalty(steady, torch.tensor([[10.0, 0.0]])).abs().max() < 1e-3

    route = make("inttrajsim", frame="route")
    framed, _ = route.in_frame(batch)
    truth = kinematic_penalty(framed["future"], framed["history"][:, -1, 2:4]).sum(-1)
    assert float(truth.median()) < 1e-3
    with torch.no_grad():
        plain, _ = route.loss(batch, 1.0, torch.Generator().manual_seed(0))
        weighted, stats = route.loss(batch, 1.0, torch.Generator().manual_seed(0),
                                     RulePenalty((1.0, 1.0, 0.0, 0.0)))
        backward_only, _ = route.loss(batch, 1.0, torch.Generator().manual_seed(0),
                                      RulePenalty((1.0, 0.0, 0.0, 0.0)))
    assert float(weighted) == pytest.approx(float(plain) + stats["feasibility"], rel=1e-4)
    assert float(plain) <= float(backward_only) <= float(weighted)
    with pytest.raises(ValueError, match="route frame"):
        make("inttrajsim").loss(batch, 1.0, None, RulePenalty((1.0, 1.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="5 penalty weights"):
        RulePenalty((1.0,) * 5)


def test_contact_depth_counts_footprint_penetration_along_a_future():
    """Known answers (route frame, 5 m x 1.8 m boxes behind the front bumper): a standing
    leader whose front is 4 m ahead overlaps the standing actor by 1 m (paid 1 m plus the 0.3 m
    margin at every step); 5.0 m ahead the boxes just touch (the margin alone); 5.5 m ahead,
    beside in the next lane (3.2 m left) or unknown, nothing. A crossing foe at right angles
    whose box covers the actor's front metre pays 1 m + margin. Its gradient pushes the
    future back."""
    from inttrajsim.open_loop import CONTACT_MARGIN_M, contact_depth

    def framed(partner_xy, partner_heading, known=True, mean=None):
        def every_step(xy):
            return torch.tensor(xy).float().view(1, 1, 1, 2).expand(1, 4, 20, 2)

        mean = torch.zeros(1, 20, 2) if mean is None else mean
        return {"history": torch.zeros(1, 20, 6), "partner_future": every_step(partner_xy),
                "partner_heading": every_step(partner_heading),
                "partner_known": torch.tensor([[known, False, False, False]])}, mean

    for xy, heading, known, paid in (((4.0, 0.0), (1.0, 0.0), True, 1.0 + CONTACT_MARGIN_M),
                                     ((5.0, 0.0), (1.0, 0.0), True, CONTACT_MARGIN_M),
                                     ((5.5, 0.0), (1.0, 0.0), True, 0.0),
                                     ((4.0, 3.2), (1.0, 0.0), True, 0.0),
                                     ((4.0, 0.0), (1.0, 0.0), False, 0.0),
                                     ((-0.1, 3.5), (0.0, 1.0), True, 1.0 + CONTACT_MARGIN_M)):
        batch, mean = framed(xy, heading, known)
        assert float(contact_depth(batch, mean)[0]) == pytest.approx(paid, abs=1e-5), (xy, heading)
    batch, mean = framed((4.0, 0.0), (1.0, 0.0), mean=torch.zeros(1, 20, 2, requires_grad=True))
    contact_depth(batch, mean).sum().backward()
    assert (mean.grad[0, :, 0] > 0).all() and (mean.grad[0, :, 1] == 0).all()


def test_partners_are_the_exemplars_their_slots_show_at_the_same_step():
    """Known answer: of three exemplars at one step and one at the next, the first shows the
    second as its neighbour 4 m ahead and a vehicle that is no exemplar (none known); the
    partner's logged future, relative to the actor, and its headings (the last one where it
    stands) are the partner's own; the same position at another step is no partner."""
    from inttrajsim.features import feature_shapes

    arrays = {k: np.zeros((4, *shape), dtype) for k, (shape, dtype) in feature_shapes().items()}
    arrays["step"] = np.array([7, 7, 7, 8])
    arrays["position"][:, :2] = [[0.0, 0.0], [4.0, 0.0], [0.0, 20.0], [4.0, 0.0]]
    arrays["position"][:, 2:] = [1.0, 0.0]
    arrays["neighbours"][0, :, -1, :2] = [[4.0, 0.0], [9.0, 0.0]]
    arrays["neighbour_mask"][0] = arrays["neighbour_step_mask"][0, :, -1] = True
    arrays["neighbours"][3, 0, -1, :2] = [-4.0, 0.0]  # at step 8 nobody is there
    arrays["neighbour_mask"][3, 0] = arrays["neighbour_step_mask"][3, 0, -1] = True
    future = np.zeros((4, 20, 2), np.float32)
    future[1, :10, 0] = np.arange(1, 11) * 0.5  # drives 5 m, then stands
    future[1, 10:, 0] = 5.0
    arrays["future"] = future
    out = partner_futures(arrays)
    assert out["partner_known"].tolist() == [[True, False, False, False]] + [[False] * 4] * 3
    np.testing.assert_allclose(out["partner_future"][0, 0], future[1] + [4.0, 0.0])
    np.testing.assert_allclose(out["partner_heading"][0, 0], np.tile([1.0, 0.0], (20, 1)))
    assert not out["partner_future"][1:].any()


def test_sumos_own_futures_never_drive_into_their_partners(short_recording, imap):
    """SUMO's recording on the `paper` plan: no exemplar's logged future comes within the
    0.3 m margin of a neighbour's or foe's logged future, though most partners are found; a
    margin beyond SUMO's 2.5 m standstill gap sees its queues."""
    from inttrajsim.open_loop import logged_contact

    arrays = recording_exemplars(short_recording, imap).arrays
    partners = partner_futures(arrays)
    assert partners["partner_known"][:, 0].sum() > 0.8 * arrays["neighbour_mask"][:, 0].sum()
    assert not logged_contact(arrays, partners=partners).any()
    assert logged_contact(arrays, margin=3.0, partners=partners).any()


def test_the_stop_line_term_counts_metres_a_plan_could_not_stop_by_a_holding_line():
    """Known answers: a line 10 m ahead holds a row at red or yellow whose logged future stops
    before it, not one whose future crosses it, not at green, not once it is behind, and a
    logged future that could not stop by it moves the limit to where it could; a mean driving
    10 m/s for 2 s, 25 m from a held line, could stop only 20 + 100 / 9 m ahead."""
    from inttrajsim.constants import SUMO_DECEL as FEASIBLE_DECEL
    from inttrajsim.penalties import held_stop_line, kinematic_penalty

    def row(line_x: float, state: str, stops_at: float) -> tuple[torch.Tensor, torch.Tensor]:
        signal = torch.zeros(8)
        signal[:4] = torch.tensor([line_x, 1.6, line_x, -1.6])
        signal[4 + SIGNAL_CLASSES.index(state)] = 1.0
        future = torch.zeros(20, 2)
        future[:, 0] = torch.clamp(torch.linspace(0.5, 1.5 * stops_at, 20), max=stops_at)
        return signal, future

    rows = [row(10.0, "r", 9.0), row(10.0, "r", 11.0), row(10.0, "G", 9.0),
            row(-2.0, "r", -3.0), row(10.0, "y", 5.0)]
    late = torch.zeros(20, 2)
    late[:, 0] = torch.arange(1, 21.0) * 0.45  # 4.5 m/s, 9 m: stops only 9 + 4.5^2 / 9 ahead
    rows.append((rows[0][0], late))
    framed = {"signal": torch.stack([r[0] for r in rows]),
              "future": torch.stack([r[1] for r in rows])}
    limits = held_stop_line(framed).tolist()
    assert limits[:5] == [10.0, math.inf, math.inf, math.inf, 10.0]
    assert limits[5] == pytest.approx(9.0 + 4.5**2 / (2 * FEASIBLE_DECEL), rel=1e-5)
    steady = torch.arange(1, 21.0).view(1, 20, 1) * torch.tensor([1.0, 0.0])
    overrun = kinematic_penalty(steady, torch.tensor([[10.0, 0.0]]), stop_line=torch.tensor(
        [25.0]))
    assert float(overrun[0, 2]) == pytest.approx(20.0 + 100.0 / (2 * FEASIBLE_DECEL) - 25.0,
                                                 rel=1e-4)
    assert float(kinematic_penalty(steady, torch.tensor([[10.0, 0.0]]), stop_line=torch.tensor(
        [math.inf]))[0, 2]) == 0.0


def test_the_yield_term_holds_a_plan_to_where_the_logged_future_rests_at_a_permissive_green():
    """Known answers: at `g` a logged future that brakes to rest 6 m ahead holds its row at
    6 m, one still rolling at its end does not, nor one resting at `G` or `r` unless the term
    holds everywhere; a mean driving 10 m/s for 2 s could stop only 20 + 100 / 9 m ahead,
    25.1 m beyond the rest, in the fourth column alone."""
    from inttrajsim.constants import SUMO_DECEL as FEASIBLE_DECEL
    from inttrajsim.penalties import held_yield_point, kinematic_penalty

    def row(state: str, rests_at: float | None) -> tuple[torch.Tensor, torch.Tensor]:
        signal = torch.zeros(8)
        signal[:4] = torch.tensor([-4.0, 1.6, -4.0, -1.6])  # already past its stop line
        signal[4 + SIGNAL_CLASSES.index(state)] = 1.0
        future = torch.zeros(20, 2)
        future[:, 0] = (torch.arange(1, 21.0) * 0.3 if rests_at is None else
                        torch.clamp(torch.linspace(0.5, 1.5 * rests_at, 20), max=rests_at))
        return signal, future

    rows = [row("g", 6.0), row("g", None), row("G", 6.0), row("r", 6.0), row("g", 0.0)]
    framed = {"signal": torch.stack([r[0] for r in rows]),
              "future": torch.stack([r[1] for r in rows])}
    assert held_yield_point(framed).tolist() == [6.0, math.inf, math.inf, math.inf, 0.0]
    assert held_yield_point(framed, everywhere=True).tolist() == [6.0, math.inf, 6.0, 6.0, 0.0]
    steady = torch.arange(1, 21.0).view(1, 20, 1) * torch.tensor([1.0, 0.0])
    overrun = kinematic_penalty(steady, torch.tensor([[10.0, 0.0]]),
                                yield_point=torch.tensor([6.0]))
    assert float(overrun[0, 2]) == 0.0
    assert float(overrun[0, 3]) == pytest.approx(20.0 + 100.0 / (2 * FEASIBLE_DECEL) - 6.0,
                                                 rel=1e-4)


def test_the_exemplars_repeated_for_yielding_are_permissive_greens_that_show_a_foe():
    """Known answer: of a permissive green with a foe, one without, and a protected green and
    a red with foes, only the first is a left turn that may have to yield."""
    from inttrajsim.train import permissive_with_foes

    signal = np.zeros((4, 8), dtype=np.float32)
    for row, state in enumerate("ggGr"):
        signal[row, 4 + SIGNAL_CLASSES.index(state)] = 1.0
    foe_mask = np.array([[True, False], [False, False], [True, True], [False, True]])
    assert permissive_with_foes({"signal": signal, "foe_mask": foe_mask}).tolist() == [
        True, False, False, False]


def test_fine_tuning_starts_from_the_checkpoints_weights_and_is_recorded(recordings, tmp_path,
                                                                         monkeypatch, capsys):
    """`train --fine-tune best.pt --epochs 1 --feasibility-weight 1`: the recipe of the
    checkpoint, its decayed learning rate, no annealing, the penalty in the metrics and the
    start checkpoint's sha256 in the config; another start checkpoint is refused."""
    import json

    from inttrajsim.recipe import fine_tune_config

    monkeypatch.setenv("INTTRAJSIM_CACHE", str(tmp_path / "cache"))
    common = ["--model", "inttrajsim", "--scale", "ci", "--data", str(recordings / "train"),
              "--epochs", "1", "--exemplars-per-epoch", "128", "--threads", "1", "--quiet"]
    assert main(["train", *common, "--frame", "route", "--perturb", "0.3", "--out",
                 str(tmp_path / "base")]) == 0
    base = tmp_path / "base" / "best.pt"
    assert main(["train", *common, "--fine-tune", str(base), "--feasibility-weight", "1",
                 "--stop-line-weight", "30", "--yield-weight", "30",
                 "--out", str(tmp_path / "tuned")]) == 0
    config = json.loads((tmp_path / "tuned" / "config.json").read_text())["train_config"]
    trained = read_checkpoint(base)["config"]
    assert config["learning_rate"] == pytest.approx(
        trained["learning_rate"] * trained["lr_decay"]**trained["epochs"])
    assert config["anneal_epochs"] == 0.0 and config["feasibility_weight"] == 1.0
    assert config["braking_weight"] is None
    assert config["stop_line_weight"] == 30.0 and config["yield_weight"] == 30.0
    # What the stage does not set it inherits: the frame and the perturbation.
    assert config["model"]["frame"] == "route" and config["perturb_share"] == 0.3
    assert len(config["init_sha256"]) == 64
    metrics = read_checkpoint(tmp_path / "tuned" / "best.pt")["metrics"]
    assert metrics[0]["beta"] == trained["beta_max"] and "train_feasibility" in metrics[0]
    capsys.readouterr()

    tuned = fine_tune_config(base, "inttrajsim", {"epochs": 1, "feasibility_weight": 1.0})
    with pytest.raises(InputError, match="not the checkpoint this fine-tuning"):
        train(tuned, recordings / "train", tmp_path / "other", "cpu", progress=False,
              init=tmp_path / "tuned" / "best.pt")
    assert main(["train", *common, "--fine-tune", str(base), "--foes", "--out",
                 str(tmp_path / "foes")]) == 0
    with_foes = json.loads((tmp_path / "foes" / "config.json").read_text())["train_config"]
    assert with_foes["model"] == {**trained["model"], "foes": True}
    tuned_foes = read_checkpoint(tmp_path / "foes" / "best.pt")["state_dict"]
    assert {k for k in tuned_foes if k.startswith("foe_")} and all(
        k in tuned_foes for k in read_checkpoint(base)["state_dict"])
    capsys.readouterr()
    no_epochs = [*common[:6], *common[8:]]
    last = str(tmp_path / "base" / "last.pt")
    for argv, message in (([*no_epochs, "--fine-tune", str(base)], "needs --epochs"),
                          ([*common, "--feasibility-weight", "1"], "need the route frame"),
                          ([*common, "--braking-weight", "30"], "need the route frame"),
                          ([*common, "--stop-line-weight", "1"], "need the route frame"),
                          ([*common, "--yield-weight", "1"], "need the route frame"),
                          ([*common, "--yield-weight", "101"], "from 0 to 100"),
                          ([*common, "--permissive-foe-repeats", "0"], "from 1 to 100"),
                          ([*common, "--permissive-foe-repeats", "3"], "pass --foes too"),
                          ([*common, "--yield-everywhere"], "pass --yield-weight too"),
                          ([*common, "--perturb", "2"], "from 0 to 1"),
                          ([*common, "--resume", last, "--foes"], "keeps its own"),
                          ([*common, "--resume", last, "--perturb", "0.5"], "keeps its own"),
                          ([*common, "--resume", last], "has trained 1 epochs already"),
                          (["--recipe", "", "--scale", "ci"], "no recipe ''"),
                          ([*common, "--fine-tune", str(base), "--frame", "world"],
                           "cannot change"),
                          ([*common[:2], "--scale", "paper", *common[4:], "--fine-tune",
                            str(base)], "keeps"),
                          ([*common, "--data", str(recordings / "train")], "repeats"),
                          ([*common, "--recipe", "rest"], "pass no"),
                          (["--recipe", "bogus", "--scale", "ci"], "no recipe 'bogus'"),
                          ([*common, "--fine-tune", str(tmp_path / "foes" / "best.pt"),
                            "--foes", "--braking-limit", "4"], "unrecognized")):
        code = None
        try:
            code = main(["train", *argv, "--out", str(tmp_path / "bad")])
        except SystemExit as exit_:  # argparse: a removed flag is no flag
            code = exit_.code
        assert code == 2
        err = capsys.readouterr().err
        assert message in err and (message == "unrecognized" or len(err.strip().splitlines()) == 1)


def test_fine_tuning_may_add_recordings_after_its_parents_but_not_replace_them(
        recordings, tmp_path, monkeypatch, capsys):
    """A fine-tuning run on its parent's recording and then another trains on both (its
    config lists them, the parent's first) and records its parent's plan steps and rules; one
    on another recording alone, or on both with the parent's not first, is refused in one line
    before any training."""
    import hashlib
    import json
    from pathlib import Path

    from inttrajsim.checkpoint import stamp_recipe

    monkeypatch.setenv("INTTRAJSIM_CACHE", str(tmp_path / "cache"))
    train_dir, other = str(recordings / "train"), str(recordings / "eval")
    common = ["--model", "inttrajsim", "--scale", "ci", "--epochs", "1",
              "--exemplars-per-epoch", "64", "--threads", "1", "--quiet"]
    assert main(["train", *common, "--data", train_dir, "--out", str(tmp_path / "base")]) == 0
    base = str(tmp_path / "base" / "best.pt")
    # as a recipe's stage records it: the fine-tuned checkpoint drives as its parent does
    stamp_recipe(base, {"name": "rest", "stage": "rest", "parent_sha256": None,
                        "replan_steps": 5, "rules": ["keep_clear"]})
    assert main(["train", *common, "--data", train_dir, "--data", other, "--fine-tune", base,
                 "--out", str(tmp_path / "more")]) == 0
    assert json.loads((tmp_path / "more" / "config.json").read_text())["data"] == [
        train_dir, other]
    assert read_checkpoint(tmp_path / "more" / "best.pt")["recipe"] == {
        "name": "rest", "stage": "fine-tune", "replan_steps": 5, "rules": ["keep_clear"],
        "parent_sha256": hashlib.sha256(Path(base).read_bytes()).hexdigest()}
    capsys.readouterr()
    for data in ([other], [other, train_dir]):
        argv = [*common, *(x for d in data for x in ("--data", d)), "--fine-tune", base,
                "--out", str(tmp_path / "bad")]
        assert main(["train", *argv]) == 2
        err = capsys.readouterr().err
        assert "trained on other recordings than the first of" in err
        assert len(err.strip().splitlines()) == 1
        assert not (tmp_path / "bad" / "best.pt").exists()


@pytest.mark.parametrize("name", sorted(MODELS))
def test_the_foe_branch_starts_at_zero_and_then_reads_the_foes(name, batch):
    """A model given the foe branch over another's weights predicts exactly what that one does
    (the branch's projection starts at zero); once the projection is not zero, the foes change
    the predictions of exactly the exemplars that have any, and only through the foe arrays."""
    plain = make(name, **TINY)
    with_foes = build_model(ModelConfig(model=name, foes=True, **TINY)).eval()
    missing, unexpected = with_foes.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith(("foe_encoder.", "foe_projection."))
                                              for k in missing)
    has_foes = batch["foe_mask"].any(1)
    assert 0 < int(has_foes.sum()) < len(has_foes)
    with torch.no_grad():
        torch.testing.assert_close(with_foes.most_likely(batch), plain.most_likely(batch),
                                   atol=0, rtol=0)
        torch.nn.init.normal_(with_foes.foe_projection.weight, std=0.1)
        moved = (with_foes.most_likely(batch) - plain.most_likely(batch)).abs().amax((1, 2))
    assert (moved[has_foes] > 0).all() and (moved[~has_foes] == 0).all()


def test_version_1_checkpoints_drive_unless_they_read_foes(tmp_path):
    """Feature version 2 only added the foe arrays: a version-1 checkpoint without the foe
    branch loads; one claiming the branch on version-1 features is refused with the fix."""
    from inttrajsim.checkpoint import content_checksum

    config = default_config("inttrajsim", "ci", seed=0)
    path = tmp_path / "v1.pt"
    save_checkpoint(path, make("inttrajsim"), config, "sha", 1, [{"epoch": 1}], None)
    old = torch.load(path, weights_only=True)
    old["feature_version"] = 1
    torch.save(old, path)
    load_checkpoint(path, expected_model="inttrajsim")
    old["config"]["model"]["foes"] = True
    old["checksum"] = content_checksum(old)
    torch.save(old, tmp_path / "v1_foes.pt")
    with pytest.raises(InputError, match="feature version 1.*retrain the model"):
        load_checkpoint(tmp_path / "v1_foes.pt")
