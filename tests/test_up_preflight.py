"""`saavn up` user mistakes stop before anything starts (issue 22): a malformed --config, an unknown --set key, an
unknown variant, --out under a regular file and a missing --data-root are one `error:` line and exit 2 from the
`saavn up` process itself, with no child started and no file written (no certs/, no cluster.json, no --out)."""

import pytest

from services.app.cli import main


def _up(tmp_path, *extra: str, out: str | None = None) -> list[str]:
    return ["up", "--preset", "tiny", "--variant", "avn", "--workers", "1", "--steps", "100",
            "--out", out or str(tmp_path / "run"), "--data-root", str(tmp_path / "data"), *extra]


@pytest.fixture
def data(tmp_path):
    (tmp_path / "data" / "metadata").mkdir(parents=True)  # a "real" tree as far as the pre-flight looks
    return tmp_path / "data"


@pytest.mark.parametrize("extra, words", [
    (("--set", "ppo.no_such_key=1"), "no_such_key"),
    (("--set", "ppo.lr=fast"), "ppo.lr"),
    (("--variant", "saavn:XYZ"), "variant"),
    (("--variant", "random"), "nothing to train"),
    (("--eval-envs", "clean,nosuchenv"), "nosuchenv"),
])
def test_a_bad_config_override_or_variant_is_one_line_and_rc_2_before_anything_starts(tmp_path, data, capsys,
                                                                                      extra, words):
    assert main(_up(tmp_path, *extra)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and words in err[0], err
    assert not (tmp_path / "run").exists()  # no certs/, no cluster.json, no logs/


def test_a_malformed_config_file_is_one_line(tmp_path, data, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("ppo: [unclosed\n")
    assert main(_up(tmp_path, "--config", str(bad))) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:"), err
    assert not (tmp_path / "run").exists()


def test_out_under_a_regular_file_is_one_line_not_a_traceback(tmp_path, data, capsys):
    (tmp_path / "FILE").write_text("x")
    assert main(_up(tmp_path, out=str(tmp_path / "FILE" / "run"))) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not a directory" in err[0], err


def test_a_missing_data_root_is_one_line_before_anything_is_written(tmp_path, capsys):
    assert main(_up(tmp_path)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--data-root" in err[0], err
    assert not (tmp_path / "run").exists()


def test_a_local_only_key_set_for_a_distributed_run_is_one_line_naming_its_distributed_twin():
    from saavn_common.errors import ConfigError
    from saavn_common.run_config import build_cluster_config

    with pytest.raises(ConfigError, match=r"ckpt_every is `saavn train --local`'s; .* reads dist.ckpt_every"):
        build_cluster_config("tiny", "avn", 1000, ["ckpt_every=5"])
    assert build_cluster_config("tiny", "avn", 1000, ["dist.ckpt_every=5"]).dist.ckpt_every == 5
