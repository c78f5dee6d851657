"""The appendix's robustness suites (evaluation/suites.py) and the observation perturbations behind them: the suites
expand to the documented envs, depth noise has the stated statistics and is reproducible per seed, blind zeroes the
visual input and leaves the audio alone, the strength sweeps differ only in V, bad names are one line."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from services.app.cli import main
from saavn_common.env.config import EnvConfig
from saavn_common.env.vector import VectorEnv
from saavn_common.errors import ConfigError, UserError
from saavn_common.evaluation import envs as envmod
from saavn_common.evaluation import output as eval_output
from saavn_common.evaluation import suites as eval_suites
from saavn_common.evaluation.tool import Request, Source, _pick_envs
from saavn_common.rl.variants import parse_variant
from saavn_common.run_config import TrainConfig

from env_world import episode, source

DOCS = Path(__file__).resolve().parents[1] / "docs" / "evaluation.md"
ATTACKED = ["clean", "PVC_random", "PVC_learned"]
EXPECTED = {
    "depth_noise": [n for e in ATTACKED for n in (e, f"{e}[depth_noise=0.01]", f"{e}[depth_noise=0.05]")],
    "blind": [n for e in ATTACKED for n in (e, f"{e}[blind]")],
    "volume_motion": [n for e in ("V_random", "PVC_random", "PVC_learned") for n in (e, f"{e}[motion=sliding]")],
    "strength": [f"P_learned[V={v}]" for v in (0.1, 0.3, 0.5, 0.7, 0.9)]
    + [f"P_random[V={v}]" for v in (0.1, 0.3, 0.5, 0.7, 0.9)],
    "strength_fix": [f"PVC_fix[V={v}]" for v in (0.1, 0.3, 0.5, 0.7, 0.9)],
    "paper": list(envmod.PROTOCOL_ENVS),
    "unseen": [n for h in ("P", "V", "C", "PVC") for n in (f"{h}_learned", f"{h}_learned[unseen]")],
}


def _world():
    def eps(scene):  # starts on nodes 3..6: clean depth 0.3..0.675, far from the [0, 1] clip for std 0.05
        return [episode(scene, s, 0, 15, eid=str(i)) for i, s in enumerate((3, 4, 5, 6))]
    return source(eps, rows=4, cols=4)


def _roll(name: str, seed: int, steps: int = 30, base: EnvConfig | None = None) -> list[dict]:
    """Observations of ``steps`` vector steps (2 envs) of one protocol env, the agent turning left on the spot."""
    cfg, _ = envmod.protocol_env(name, base or EnvConfig(max_steps=500), 1)
    venv = VectorEnv(_world(), None, 2, cfg, seed=seed)
    out = [venv.reset()]
    for _ in range(steps):
        out.append(venv.step(np.full(2, 2, np.int64), None)[0])
    venv.close()
    return out


def test_suites_expand_to_the_documented_envs():
    docs = DOCS.read_text()
    for suite, names in EXPECTED.items():
        got = envmod.parse_env_names(f"suite:{suite}")
        assert got == names, suite
        assert all(isinstance(n, eval_suites.SuiteEnv) and n.suite == suite for n in got)
        assert f"`suite:{suite}`" in docs, f"docs/evaluation.md does not document suite:{suite}"
    appendix = envmod.parse_env_names("suite:appendix")
    assert set(appendix) == {n for s in ("depth_noise", "blind", "volume_motion", "strength") for n in EXPECTED[s]}
    assert "`suite:appendix`" in docs
    # mixed with plain names: order kept, duplicates dropped, an explicit name stays explicit (it must apply)
    mixed = envmod.parse_env_names("PVC_learned,suite:blind,clean[blind]")
    assert mixed[:3] == ["PVC_learned", "clean", "clean[blind]"] and not eval_suites.optional(mixed[0])


def test_depth_noise_has_the_stated_statistics_and_is_reproducible():
    clean, noisy = _roll("clean", 7), _roll("clean[depth_noise=0.05]", 7)
    d0 = np.stack([o["depth"] for o in clean])
    d1 = np.stack([o["depth"] for o in noisy])
    assert (d0 > 0.25).all() and (d0 < 0.75).all()  # no clipping can touch these pixels
    diff = (d1 - d0).ravel()
    n = diff.size
    assert abs(diff.mean()) < 4 * 0.05 / np.sqrt(n)
    assert diff.std() == pytest.approx(0.05, rel=0.05)
    assert abs(np.corrcoef(diff[:-1], diff[1:])[0, 1]) < 0.1  # independent per pixel
    again = np.stack([o["depth"] for o in _roll("clean[depth_noise=0.05]", 7)])
    other = np.stack([o["depth"] for o in _roll("clean[depth_noise=0.05]", 8)])
    assert np.array_equal(again, d1) and not np.array_equal(other, d1)
    # the noise has its own stream: same audio, same episodes as without it; clipped to the depth range
    assert all(np.array_equal(a["spectrogram"], b["spectrogram"]) for a, b in zip(clean, noisy))
    big = np.stack([o["depth"] for o in _roll("clean[depth_noise=1]", 7, steps=3)])
    assert big.min() == 0.0 and big.max() == 1.0


def test_blind_zeroes_the_visual_input_and_leaves_audio_unchanged():
    base = EnvConfig(max_steps=500, rgb=True)
    seeing, blind = _roll("PVC_random", 3, base=base), _roll("PVC_random[blind]", 3, base=base)
    assert any(o["depth"].any() and o["rgb"].any() for o in seeing)
    for a, b in zip(seeing, blind):
        assert not b["depth"].any() and not b["rgb"].any()
        assert b["depth"].shape == a["depth"].shape and b["rgb"].dtype == a["rgb"].dtype
        assert np.array_equal(a["spectrogram"], b["spectrogram"])  # the attacker and the sound are untouched
    cfg, text = envmod.protocol_env("clean[blind]", EnvConfig(), 1)
    assert cfg.blind and cfg.num_attackers == 0 and "blind" in text


def test_perturbations_are_run_independent():
    """A run trained with depth noise or blind is still scored without them unless the env says so."""
    run = EnvConfig(depth_noise_std=0.3, blind=True)
    for name in ("clean", "PVC_random", "P_fix"):
        cfg, _ = envmod.protocol_env(name, run, 1)
        assert (cfg.depth_noise_std, cfg.blind) == (0.0, False), name
    cfg, _ = envmod.protocol_env("P_random[V=0.5,depth_noise=0.01,blind]", run, 1)
    assert (cfg.depth_noise_std, cfg.blind, cfg.attacker.vol_fix) == (0.01, True, 0.5)


def test_strength_sweeps_differ_only_in_v():
    v = parse_variant("saavn:P")
    for prefix, suite in (("P_learned", "strength"), ("P_random", "strength"), ("PVC_fix", "strength_fix")):
        names = [n for n in envmod.parse_env_names(f"suite:{suite}") if n.startswith(prefix + "[")]
        cfgs = [dataclasses.asdict(envmod.env_config(n, EnvConfig(), v, 1)) for n in names]
        assert [c["attacker"]["vol_fix"] for c in cfgs] == list(eval_suites.STRENGTHS)
        for c in cfgs:
            c["attacker"]["vol_fix"] = None
        assert all(c == cfgs[0] for c in cfgs), prefix
        assert cfgs[0]["attacker"]["cat_fix"] == "person6" and cfgs[0]["attacker"]["vol_motion"] == "skipping"


def test_saavn_eval_skips_the_suites_learned_envs_without_an_attacker():
    avn = TrainConfig(variant="avn")
    src = Source(Path("avn.pt"), {}, avn, parse_variant("avn"), 0)
    req = Request(Path("avn.pt"), Path("."), envs=envmod.parse_env_names("suite:blind"))
    envs, skipped = _pick_envs(req, src, src, None)
    assert [e.name for e in envs] == ["clean", "clean[blind]", "PVC_random", "PVC_random[blind]"]
    assert skipped == ["PVC_learned", "PVC_learned[blind]"]
    with pytest.raises(UserError, match="PVC_learned"):  # named explicitly it must apply
        _pick_envs(dataclasses.replace(req, envs=["clean", "PVC_learned"]), src, src, None)


def test_bad_suite_is_one_config_error_line(capsys):
    with pytest.raises(ConfigError, match=r"unknown suite 'suite:nope' \(known: suite:paper, "):
        envmod.parse_env_names("clean,suite:nope")
    for bad in ("clean[V=0.5]", "clean[depth_noise=-1]", "P_fix[blind=maybe]"):
        with pytest.raises(ConfigError, match="--envs"):
            envmod.parse_env_names(bad)
    rc = main(["eval", "--checkpoint", "missing.pt", "--envs", "suite:nope"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "unknown suite" in err


def test_markdown_shows_the_change_against_the_plain_env():
    def pol(spl, reward):
        return {"metrics": {m: {"mean": x, "se": 0.0} for m, x in (("spl", spl), ("reward", reward))}}
    report = {"variant": "saavn:PVC", "envs": [
        {"env": "PVC_learned", "policies": {"agent": pol(0.478, 17.3)}},
        {"env": "PVC_learned[blind]", "policies": {"agent": pol(0.333, 15.1)}},
        {"env": "P_learned[V=0.3]", "policies": {"agent": pol(0.2, 1.0)}}]}  # no plain P_learned: no row
    lines = eval_output.deltas(report)
    assert lines[-1] == "| saavn:PVC | PVC_learned[blind] | PVC_learned | -0.145 | -2.2 |" and len(lines) == 6
