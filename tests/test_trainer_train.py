"""Stage-1 training, resume, evaluation, CLI and bad input, on a tiny generated dataset.

The dataset (40 `--no-video` samples of 6 built-in scenes, one of them held out) is made once per
session; models are the `tiny` preset, so the whole file runs in about a minute on 2 CPU cores.
"""
from __future__ import annotations

import json
import shutil
import signal

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import cli
import dataengine
from dataengine.config import load_config
from dataengine.errors import UserError
from trainer import train as T
from trainer.config import stage1_config
from trainer.evaluate import evaluate
from trainer.intent import IntentModel


@pytest.fixture(scope="session")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("s1") / "data"
    dataengine.generate(n=40, out=out, workers=1, seed=0, config=load_config(None, sim_scenes=6, samples_per_scene_block=4, render={"video": False}),
                        progress=False)
    return out


def tiny(data, out, **kw):
    return stage1_config("tiny", data=str(data), out=str(out), **kw)


def test_a_few_steps_lower_the_loss(data, tmp_path):
    r = T.train(tiny(data, tmp_path / "run", steps=40), progress=False)
    loss = [h["loss"] for h in r["history"]]
    assert np.mean(loss[-5:]) < 0.8 * np.mean(loss[:5])
    ck = tmp_path / "run" / "checkpoints"
    assert (ck / "last").resolve().name == "000040"
    for f in ("pretrained_model/config.json", "pretrained_model/model.safetensors", "training_state/state.pt"):
        assert (ck / "last" / f).exists()
    assert (tmp_path / "run" / "loss.png").stat().st_size > 0


def test_overfitting_16_samples_reaches_full_accuracy(data, tmp_path):
    cfg = tiny(data, tmp_path / "run", steps=240, train_samples=16, augment=False, lr=4e-3, warmup=20)
    T.train(cfg, progress=False)
    res = evaluate(tmp_path / "run", data, split="train", limit=16, progress=False)
    assert res["figures"]["all"]["model"]["samples"] == 16
    assert res["figures"]["all"]["model"]["accuracy"] == 1.0


def test_resume_continues_with_the_same_next_loss(data, tmp_path):
    whole = T.train(tiny(data, tmp_path / "a", steps=6, save_every=4, augment={}), progress=False)
    part = T.train(tiny(data, tmp_path / "b", steps=4, save_every=4, augment={}), progress=False)
    assert [h["loss"] for h in part["history"]] == [h["loss"] for h in whole["history"][:4]]
    rest = T.resume(tmp_path / "b", steps=6, progress=False)
    assert rest["history"][0]["step"] == 5
    assert [h["loss"] for h in rest["history"]] == [h["loss"] for h in whole["history"][4:]]


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(data, tmp_path, monkeypatch):
    real = IntentModel.forward
    calls = {"n": 0}

    def forward(self, batch):
        out = real(self, batch)
        calls["n"] += 1
        if calls["n"] == 4:
            out.loss = out.loss * float("nan")
        return out

    monkeypatch.setattr(IntentModel, "forward", forward)
    with pytest.raises(T.TrainingDiverged, match=r"step 4.*checkpoints/000002"):
        T.train(tiny(data, tmp_path / "run", steps=10, save_every=2), progress=False)
    assert (tmp_path / "run" / "checkpoints" / "last").resolve().name == "000002"


def test_tiny_paligemma_trains_saves_and_loads_with_identical_answers(data, tmp_path):
    from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration
    pg = PaliGemmaConfig(
        vision_config=dict(model_type="siglip_vision_model", hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                           num_attention_heads=2, image_size=32, patch_size=8),
        text_config=dict(model_type="gemma", vocab_size=1000, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=2, num_key_value_heads=1, head_dim=32),
        image_token_id=999, projection_dim=64)
    torch.manual_seed(0)
    PaliGemmaForConditionalGeneration(pg).save_pretrained(tmp_path / "pg")
    cfg = tiny(data, tmp_path / "run", steps=3, weights=str(tmp_path / "pg"), model={"backbone": "paligemma"})
    T.train(cfg, progress=False)
    model = IntentModel.from_pretrained(tmp_path / "run" / "checkpoints" / "last")
    assert model.config.input_size == (32, 32) and model.config.paligemma["text_config"]["hidden_size"] == 64
    s = dataengine.read_sample(data, 0)
    h = np.array(s.label["gesture"]["features"], np.float32)
    a = model.predict(s.keyframe_images(), h, s.label["instruction"])
    model.save_pretrained(tmp_path / "again")
    b = IntentModel.from_pretrained(tmp_path / "again").predict(s.keyframe_images(), h, s.label["instruction"])
    assert a.text == b.text and len(a.targets) >= 1
    assert len(a.kv_cache) == 2 and a.kv_cache[0][0].shape[1] == 1        # Gemma's one KV head
    torch.testing.assert_close(a.kv_cache[1][1], b.kv_cache[1][1], atol=0, rtol=0)


def test_cli_trains_evaluates_and_predicts(data, tmp_path):
    runner = CliRunner()
    r = runner.invoke(cli.gestrain, ["stage1", "--preset", "tiny", "--data", str(data), "--out", str(tmp_path / "run"),
                                     "--steps", "4", "--quiet", "--no-gesture-mlp"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "run" / "train_config.json").read_text())["model"]["gesture_tokens"] is False
    r = runner.invoke(cli.gestrain, ["eval-intent", "--ckpt", str(tmp_path / "run"), "--data", str(data), "--quiet",
                                     "--out", str(tmp_path / "ev")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "ev" / "intent_eval.json").read_text())
    assert res["figures"]["all"]["model"]["samples"] == res["figures"]["all"]["baseline"]["samples"] > 0
    assert {"model", "baseline"} <= set(res["figures"]["objects>=7"]) if "objects>=7" in res["figures"] else True
    assert (tmp_path / "ev" / "failures.png").exists()
    r = runner.invoke(cli.gestrain, ["predict", "--ckpt", str(tmp_path / "run"), "--sample", f"{data}:1",
                                     "--out", str(tmp_path / "p.png")])
    assert r.exit_code == 0, r.output
    assert "answer:" in r.output and (tmp_path / "p.png").stat().st_size > 0
    # the same sample as a frames folder, its gesture vectors and instruction
    s = dataengine.read_sample(data, 1)
    (tmp_path / "frames").mkdir()
    for j, im in enumerate(s.keyframe_images()):
        cv2.imwrite(str(tmp_path / "frames" / f"{j:02d}.png"), im[:, :, ::-1])
    (tmp_path / "g.json").write_text(json.dumps(s.label["gesture"]["features"]))
    r2 = runner.invoke(cli.gestrain, ["predict", "--ckpt", str(tmp_path / "run"), "--frames", str(tmp_path / "frames"),
                                      "--gesture", str(tmp_path / "g.json"), "--instruction", s.label["instruction"],
                                      "--out", str(tmp_path / "p2.png")])
    assert r2.exit_code == 0, r2.output
    assert (tmp_path / "p2.png").stat().st_size > 0 and "answer:" in r2.output


def _rewrite_with_version(shard, version, monkeypatch):
    """The same samples in a shard that says it is format `version`."""
    from dataengine.shards import ShardReader, ShardWriter
    from schemas import shard as S
    with ShardReader(shard) as r:
        samples = [r.read(k) for k in range(len(r))]
        config_hash = r.config_hash
    monkeypatch.setattr(S, "VERSION", version)
    w = ShardWriter(shard, config_hash)
    for smp in samples:
        w.write(smp)
    w.close()


def one_error(r) -> str:
    """The one error line of a failed command (exit 2, no traceback)."""
    assert r.exit_code == 2 and "Traceback" not in r.output, r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, r.output
    return lines[0]


@pytest.mark.parametrize("case,expect", [("missing shard", "listed in the manifest but missing"),
                                         ("corrupt shard", "truncated or corrupt"),
                                         ("other version", "this reader reads gesvla-shard v1, v2"),
                                         ("empty split", "split has no samples"),
                                         ("other model", "not a gesvla-intent checkpoint"),
                                         ("other keypoints", "come from gt keypoints, not mediapipe"),
                                         ("a shard, not a folder", "a file, not a dataset folder")])
def test_bad_input_gives_one_line_and_a_nonzero_exit(case, expect, data, tmp_path, monkeypatch):
    d = tmp_path / "data"
    shutil.copytree(data, d, ignore=shutil.ignore_patterns(".cache"))
    shard = sorted(d.glob("train-*.mcap"))[0]
    args = ["stage1", "--preset", "tiny", "--data", str(d), "--out", str(tmp_path / "run"), "--quiet"]
    if case == "missing shard":
        shard.unlink()
    elif case == "corrupt shard":
        shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    elif case == "other version":
        _rewrite_with_version(shard, 99, monkeypatch)
        monkeypatch.undo()
    elif case == "empty split":
        T.train(tiny(data, tmp_path / "ckpt", steps=1), progress=False)
        manifest = json.loads((d / "manifest.json").read_text())
        manifest["shards"] = [sh for sh in manifest["shards"] if sh["split"] != "val"]
        (d / "manifest.json").write_text(json.dumps(manifest))
        args = ["eval-intent", "--ckpt", str(tmp_path / "ckpt"), "--data", str(d), "--split", "val", "--quiet"]
    elif case == "other model":
        (tmp_path / "ckpt").mkdir()
        (tmp_path / "ckpt" / "config.json").write_text(json.dumps({"model_type": "gpt2"}))
        args = ["eval-intent", "--ckpt", str(tmp_path / "ckpt"), "--data", str(d), "--quiet"]
    elif case == "other keypoints":
        T.train(tiny(data, tmp_path / "ckpt", steps=1), progress=False)
        args = ["eval-intent", "--ckpt", str(tmp_path / "ckpt"), "--data", str(d), "--keypoints", "mediapipe", "--quiet"]
    elif case == "a shard, not a folder":
        args[args.index("--data") + 1] = str(shard)
    assert expect in one_error(CliRunner().invoke(cli.gestrain, args))
    if case == "corrupt shard":   # the keyframe cache it was building is not left half-made
        assert not list((d / ".cache").glob("*.partial")), list((d / ".cache").iterdir())


@pytest.mark.parametrize("args,expect", [
    (["stage1", "--device", "tpu"], "device must be auto, cpu, mps, cuda or cuda:N"),
    (["stage1", "--bins", "1"], "num_bins (--bins) must be in 2..1024"),
    (["stage1", "--lr", "-1"], "lr must be a number above 0"),
    (["stage1", "--lr", "nan"], "lr must be a number above 0"),
    (["stage1", "--input-size", "0x0"], "input_size must be two whole numbers"),
    (["stage1", "--precision", "bogus"], "precision must be one of auto, fp32, bf16"),
    (["stage1", "--steps", "0"], "options: steps must be a whole number >= 1"),
    (["eval-intent", "--batch-size", "0"], "--batch-size must be at least 1"),
    (["eval-intent", "--device", "tpu"], "--device must be auto, cpu, mps, cuda or cuda:N"),
    (["eval-intent", "--min-objects", "0"], "--min-objects must be at least 1"),
    (["eval-intent", "--limit", "-1"], "--limit must be 0 (all) or more"),
    (["eval-intent", "--split", "test"], "--split must be val or train"),
    (["eval-intent", "--out", "/proc/no-such-dir/ev"], "cannot write the evaluation there"),
    (["predict", "--sample", "{data}:-1"], "INDEX 0 or more"),
])
def test_bad_options_are_one_line_before_any_work(args, expect, data, tmp_path):
    base = {"stage1": ["--preset", "tiny", "--data", str(data), "--out", str(tmp_path / "run"), "--quiet"],
            "eval-intent": ["--ckpt", str(tmp_path / "none"), "--data", str(data), "--quiet"],
            "predict": ["--ckpt", str(tmp_path / "none")]}[args[0]]
    assert expect in one_error(CliRunner().invoke(cli.gestrain, [args[0], *base, *[a.format(data=data) for a in args[1:]]]))
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("content,expect,name", [(b"\xff\xfe\x00", "not a text file", "s1.yaml"),
                                                 (b"steps: [1\nlr: 2\n", "not valid YAML", "s1.yaml"),
                                                 (b"[]", "expected a mapping of settings", "s1.json"),   # read as {}
                                                 (b"0", "expected a mapping of settings", "s1.json")])
def test_an_unreadable_config_file_is_one_line(content, expect, name, data, tmp_path):
    f = tmp_path / name
    f.write_bytes(content)
    r = CliRunner().invoke(cli.gestrain, ["stage1", "--preset", "tiny", "--config", str(f), "--data", str(data),
                                          "--out", str(tmp_path / "run"), "--quiet"])
    assert r.exit_code == 2 and "Traceback" not in r.output, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {f}: {expect}"), r.output


def test_a_run_folder_that_is_a_file_is_one_line(data, tmp_path):
    blocker = tmp_path / "run"
    blocker.write_text("mine")
    r = CliRunner().invoke(cli.gestrain, ["stage1", "--preset", "tiny", "--data", str(data), "--out", str(blocker),
                                          "--quiet"])
    assert "is a file, not a run folder" in one_error(r) and blocker.read_text() == "mine"


def test_a_new_run_refuses_a_folder_that_holds_one(data, tmp_path):
    T.train(tiny(data, tmp_path / "run", steps=1), progress=False)
    with pytest.raises(UserError, match="--resume"):
        T.train(tiny(data, tmp_path / "run", steps=1), progress=False)


@pytest.mark.parametrize("settings,expect", [({"augment": {"foo": 1}}, "unexpected keyword"),
                                             ({"tasks": "grab_and_move"}, "tasks must be a list"),
                                             ({"tasks": ["grab", "juggle"]}, "unknown task(s) juggle"),
                                             ({"save_every": 0}, "save_every must be a whole number >= 1"),
                                             ({"steps": "abc"}, "steps must be a whole number >= 1"),
                                             # model shapes: tracebacks from torch, or a model of width 0 trained
                                             ({"model": {"d_model": -4}}, "model.d_model must be a whole number >= 1, got -4"),
                                             ({"model": {"d_model": 0}}, "model.d_model must be a whole number >= 1, got 0"),
                                             ({"model": {"gesture_hidden": -1}}, "model.gesture_hidden must be a whole"),
                                             ({"model": {"n_layers": 0}}, "model.n_layers must be a whole number >= 1"),
                                             ({"model": {"cnn_channels": [0, 0, 0]}}, "model.cnn_channels must be a list"),
                                             ({"model": {"ray_samples": [0.03, "x"]}}, "model.ray_samples must be a list"),
                                             ({"model": {"dropout": 1.5}}, "model.dropout must be a number in [0, 1)"),
                                             ({"model": {"n_heads": 5}}, "model.d_model 64 is not a multiple of n_heads 5"),
                                             ({"model": {"max_keyframes": 0}},
                                              "model.max_keyframes (--keyframes) must be a whole number >= 1")])
def test_a_bad_config_file_is_one_line_naming_it(settings, expect, data, tmp_path):
    f = tmp_path / "s1.json"
    f.write_text(json.dumps(settings))
    r = CliRunner().invoke(cli.gestrain, ["stage1", "--preset", "tiny", "--config", str(f), "--data", str(data),
                                          "--out", str(tmp_path / "run"), "--quiet"])
    line = one_error(r)
    assert str(f) in line and expect in line
    assert not (tmp_path / "run").exists()


def test_resume_after_the_time_limit_asks_for_more_time_and_drops_rerun_log_rows(data, tmp_path):
    run = tmp_path / "run"
    T.train(tiny(data, run, steps=6, save_every=4), progress=False)
    # as if it had crashed after step 6 without saving: rows 5 and 6 will be run again
    shutil.rmtree(run / "checkpoints" / "000006")
    (run / "checkpoints" / "last").unlink()
    (run / "checkpoints" / "last").symlink_to("000004")
    T.resume(run, steps=8)
    steps = [json.loads(r)["step"] for r in (run / "log.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 9))
    cfg = json.loads((run / "train_config.json").read_text())
    cfg["max_minutes"] = 1e-6
    (run / "train_config.json").write_text(json.dumps(cfg))
    with pytest.raises(UserError, match="time limit"):
        T.resume(run, steps=12)


def test_resume_refuses_the_flags_it_cannot_apply_and_a_time_limit_stop_says_so(data, tmp_path):
    """--resume ran on as set up and silently dropped --lr, --batch-size, --device...; a run that
    the time limit (sim-cpu's 60 min) stopped said only 'trained 3 steps'."""
    run = tmp_path / "run"
    r = CliRunner().invoke(cli.gestrain, ["stage1", "--preset", "tiny", "--data", str(data), "--out", str(run),
                                          "--steps", "400", "--max-minutes", "0.005", "--quiet"])
    assert r.exit_code == 0, r.output + (r.stderr or "")
    steps = int(r.output.split("trained ")[1].split(" ")[0])
    assert steps < 400 and "(stopped at its time limit, 0.005 min: `gestrain stage1 --out" in r.output, r.output
    r = CliRunner().invoke(cli.gestrain, ["stage1", "--resume", "--out", str(run), "--steps", "400", "--lr", "0.5",
                                          "--preset", "sim-gpu", "--no-augment"])
    line = one_error(r)
    assert line == (f"error: --resume continues the run in {run} as it was set up; --preset, --lr, --no-augment "
                    "cannot change it (only --steps and --max-minutes can). Start a new run with --init to "
                    "change them"), line
    # No run there: that is what is wrong, not the flags given with --resume.
    r = CliRunner().invoke(cli.gestrain, ["stage1", "--resume", "--out", str(tmp_path / "nope"), "--data", str(data)])
    assert one_error(r) == f"error: {tmp_path / 'nope'}: nothing to resume (no checkpoints/last or train_config.json)"


def test_a_dataset_with_no_val_samples_trains_and_says_there_is_no_validation(tmp_path, caplog):
    """--val-every on a one-scene dataset (all train) gave no validation loss and no word why."""
    import logging
    out = tmp_path / "one"
    dataengine.generate(n=4, out=out, workers=1, seed=0, progress=False,
                        config=load_config(None, sim_scenes=1, samples_per_scene_block=4, render={"video": False}))
    with caplog.at_level(logging.WARNING, logger="gesdata"):
        T.train(tiny(out, tmp_path / "run", steps=1, val_every=1, batch_size=2), progress=False)
    assert any(f"{out}: no val samples, so no validation loss is computed" in r.getMessage() for r in caplog.records)


def test_a_depth_input_model_reads_the_depth_and_refuses_frames_without_it(data, tmp_path):
    """`depth_input`: the ray tokens read the scene depth; training, evaluation and predict give it
    (a sample carries it, a frames folder needs --depth), and the depth does change the answer's
    logits."""
    cfg = tiny(data, tmp_path / "run", steps=4, model={"depth_input": True})
    T.train(cfg, progress=False)
    res = evaluate(tmp_path / "run", data, limit=4, progress=False)
    assert res["figures"]["all"]["model"]["samples"] == 4
    model = IntentModel.from_pretrained(tmp_path / "run" / "checkpoints" / "last")
    assert model.config.depth_input
    s = dataengine.read_sample(data, 1)
    h = np.asarray(s.label["gesture"]["features"], np.float32)
    a = model.predict(s.keyframe_images(), h, s.label["instruction"], s.intrinsics, s.depth())
    b = model.predict(s.keyframe_images(), h, s.label["instruction"], s.intrinsics, 1.3 * s.depth())
    assert not torch.equal(a.kv_cache[0][0], b.kv_cache[0][0])
    with pytest.raises(UserError, match="reads the scene depth"):
        model.predict(s.keyframe_images(), h, s.label["instruction"], s.intrinsics)
    runner = CliRunner()
    r = runner.invoke(cli.gestrain, ["predict", "--ckpt", str(tmp_path / "run"), "--sample", f"{data}:1",
                                     "--out", str(tmp_path / "s.png")])
    assert r.exit_code == 0 and "answer:" in r.output, r.output          # the shard gives the depth
    (tmp_path / "frames").mkdir()
    for j, im in enumerate(s.keyframe_images()):
        cv2.imwrite(str(tmp_path / "frames" / f"{j:02d}.png"), im[:, :, ::-1])
    (tmp_path / "g.json").write_text(json.dumps(s.label["gesture"]["features"]))
    args = ["predict", "--ckpt", str(tmp_path / "run"), "--frames", str(tmp_path / "frames"), "--gesture",
            str(tmp_path / "g.json"), "--instruction", s.label["instruction"], "--out", str(tmp_path / "p.png")]
    r = runner.invoke(cli.gestrain, args)
    assert r.exit_code != 0 and "give --depth FILE" in r.output and "Traceback" not in r.output
    np.save(tmp_path / "depth.npy", s.depth())
    r = runner.invoke(cli.gestrain, args + ["--depth", str(tmp_path / "depth.npy")])
    assert r.exit_code == 0, r.output
    # the preset's depth input can be switched off from the command line
    (tmp_path / "d.yaml").write_text("model:\n  depth_input: true\n")
    r = runner.invoke(cli.gestrain, ["stage1", "--preset", "tiny", "--config", str(tmp_path / "d.yaml"), "--data",
                                     str(data), "--out", str(tmp_path / "rgb"), "--steps", "1", "--quiet",
                                     "--no-depth-input"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "rgb" / "train_config.json").read_text())["model"]["depth_input"] is False
    np.save(tmp_path / "small.npy", s.depth()[::2, ::2])
    r = runner.invoke(cli.gestrain, args + ["--depth", str(tmp_path / "small.npy")])
    assert r.exit_code != 0 and "small.npy" in r.output and "Traceback" not in r.output


@pytest.mark.parametrize("sig, group", [(signal.SIGINT, False), (signal.SIGTERM, True)])
def test_ctrl_c_saves_a_checkpoint_that_resume_continues(data, tmp_path, sig, group):
    """And so does a SIGTERM to the whole process group, as `timeout` and batch schedulers send it:
    it killed the data loader's worker, and the update raised "DataLoader worker (pid ...) is
    killed by signal: Terminated" with no checkpoint saved (a README walkthrough)."""
    from cli_process import interrupt_cli
    run, log = tmp_path / "run", tmp_path / "run" / "log.jsonl"
    code, err = interrupt_cli("gestrain", ["stage1", "--preset", "tiny", "--data", data, "--out", run, "--steps", 100000,
                                           "--save-every", 100000, "--workers", 1, "--quiet"],
                              ready=lambda: log.exists() and len(log.read_text().splitlines()) >= 3,
                              sig=sig, group=group)
    assert code == 2 and "Traceback" not in err, err
    step = int(err.split("interrupted at step ")[1].split(" ")[0])
    assert step >= 3 and "--resume` continues" in err
    state = json.loads((run / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())
    assert state["step"] == step
    assert T.resume(run, steps=step + 2, progress=False)["steps"] == step + 2


@pytest.mark.parametrize("at, kept", [("forward", "no checkpoint was saved"),
                                       ("save", r"checkpoint \S+/checkpoints/000004 \(step 4\) is kept; `gestrain stage1 --out")])
def test_a_second_ctrl_c_says_which_checkpoint_is_kept(at, kept, data, tmp_path, monkeypatch):
    """A second Ctrl-C stops at once (KeyboardInterrupt where the run is): it said only
    "interrupted", though the checkpoint the first one asked for may just have been saved."""
    calls = {"n": 0}

    def interrupt_on(n, real):
        def wrapped(*args, **kwargs):
            calls["n"] += 1
            if calls["n"] == n:
                raise KeyboardInterrupt
            return real(*args, **kwargs)
        return wrapped

    if at == "forward":      # in the first step
        monkeypatch.setattr(IntentModel, "forward", interrupt_on(1, IntentModel.forward))
    else:                    # just after the second checkpoint (step 4) is written
        monkeypatch.setattr(T, "_write_loss_png", interrupt_on(2, T._write_loss_png))
    step = 0 if at == "forward" else 4
    with pytest.raises(UserError, match=rf"stopped at once at step {step} of 10: {kept}") as e:
        T.train(tiny(data, tmp_path / "run", steps=10, save_every=2), progress=False)
    assert e.value.exit_code == 130     # the CLI's exit code: as Ctrl-C's before, not a mistake's 2


def test_a_checkpoint_config_with_a_bad_shape_names_the_file(tmp_path):
    """eval-intent or predict on a damaged config.json said only "d_model must be ..."."""
    from trainer.intent.configuration_intent import MODEL_TYPE, IntentConfig
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"model_type": MODEL_TYPE, "d_model": 0}))
    with pytest.raises(UserError, match=rf"^{path}: d_model must be a whole number >= 1, got 0$"):
        IntentConfig.load(path)
    with pytest.raises(UserError, match=r"^mlp_ratio must be a number above 0, got 1000"):   # not OverflowError
        IntentConfig(mlp_ratio=10 ** 400)
    assert IntentConfig(ray_samples=(0.0, 0.05)).ray_samples == (0.0, 0.05)   # the fingertip itself is a point
