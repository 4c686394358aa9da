"""Site configuration (hrsg serve / hrsg up --config site.toml): paths relative to the site
file's folder, options checked at the edge."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.errors import ConfigError
from services.runtime.config import ReplayOptions, from_json, load_site_config, to_json
from services.transport.zenoh_bus import make_config


def test_relative_paths_are_relative_to_the_site_file(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    site_dir = tmp_path / "site"
    (site_dir / "zenoh").mkdir(parents=True)
    conf = site_dir / "zenoh" / "host.json5"
    conf.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:17001"]}, '
                    'scouting: {multicast: {enabled: false}}}')
    site = site_dir / "site.toml"
    site.write_text('[zenoh]\nconfig_file = "zenoh/host.json5"\n'
                    '[replay]\nfile = "data/unit1.csv"\ntags = "data/unit1.tags.toml"\n'
                    '[record]\nout = "runs/site.mcap"\n')
    monkeypatch.chdir(tmp_path)  # anywhere but the site's folder
    cfg = load_site_config(str(site.relative_to(tmp_path)))
    assert cfg.zenoh.config_file is not None
    assert Path(cfg.zenoh.config_file).resolve() == conf
    assert cfg.replay is not None and cfg.record is not None
    assert Path(cfg.replay.file).resolve() == site_dir / "data" / "unit1.csv"
    assert Path(cfg.replay.tags or "").resolve() == site_dir / "data" / "unit1.tags.toml"
    assert Path(cfg.record.out).resolve() == site_dir / "runs" / "site.mcap"
    # the file is found and read, its endpoints kept (no --listen given)
    assert "17001" in make_config(cfg.zenoh).get_json("listen/endpoints")


def test_absolute_paths_stay(tmp_path: Path) -> None:
    conf = tmp_path / "elsewhere" / "z.json5"
    site = tmp_path / "site.toml"
    site.write_text(f'[zenoh]\nconfig_file = "{conf}"\n')
    assert load_site_config(str(site)).zenoh.config_file == str(conf)


def test_first_seq_options_checked_and_carried(tmp_path: Path) -> None:
    site = tmp_path / "site.toml"
    site.write_text('[replay]\nfile = "x.csv"\nfirst_seq = -1\n')
    with pytest.raises(ConfigError, match="first_seq"):
        load_site_config(str(site))
    with pytest.raises(ConfigError):
        ReplayOptions(file="x.csv", first_raw_seq=-5)
    site.write_text('[replay]\nfile = "x.csv"\nfirst_seq = 42\nfirst_raw_seq = 97\n')
    cfg = load_site_config(str(site))
    assert cfg.replay is not None
    assert (cfg.replay.first_seq, cfg.replay.first_raw_seq) == (42, 97)
    assert from_json(to_json(cfg)).replay == cfg.replay  # reaches --processes children


def test_command_line_endpoints_keep_the_sites_transport_policy() -> None:
    # hrsg up/serve --listen/--connect replace the site's endpoints as a set, but the site's
    # block_close_s (a batch run's "never close a link held by backpressure") stays.
    from hrsg.options import override_zenoh
    from services.transport.zenoh_options import ZenohOptions

    site = ZenohOptions(connect=("tcp/10.0.0.5:7447",), block_close_s=120.0)
    assert override_zenoh(site, ZenohOptions()) is site
    got = override_zenoh(site, ZenohOptions(listen=("tcp/127.0.0.1:7000",)))
    assert got.listen == ("tcp/127.0.0.1:7000",) and got.connect == ()
    assert got.block_close_s == 120.0


def test_every_table_is_typed_and_a_typo_names_file_line_and_key(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One loader for every options table: unknown keys and wrong types are refused with
    the file, the line and the key, and `hrsg up` refuses them before anything starts."""
    from hrsg.cli import main
    from services.runtime.loader import check_run

    site = tmp_path / "site.toml"
    cases = {
        '[replay]\nfile = "x.csv"\nsped = 2\n': r"site.toml:3: \[replay\] sped: unknown option",
        '[replay]\nfile = "x.csv"\n\n[services.estimator]\nreject_summary_s = "soon"\n':
            r"site.toml:5: \[services.estimator\] reject_summary_s: Expected `float`",
        '[replay]\nfile = "x.csv"\n[services.leakage.detector]\nmin_leak_kg_s = 0.5\nbogus = 1\n':
            r"site.toml:5: \[services.leakage.detector\] bogus: unknown option",
        '[replay]\nfile = "x.csv"\n[services.estimatr]\n':
            r"site.toml:3: \[services.estimatr\]: no such service",
        '[replay]\nfile = "x.csv"\n[services.supervisor]\nbackoff_factor = 0.5\n':
            r"\[services.supervisor\]: backoff_factor must be >= 1",
    }
    for text, match in cases.items():
        site.write_text(text)
        with pytest.raises(ConfigError, match=match):
            check_run(load_site_config(str(site)))
        assert main(["up", "--config", str(site)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "Traceback" not in err[0], err
    site.write_text('[services.tail]\nenabled = false\n[services.model]\nfit_hours = 2\n')
    check_run(load_site_config(str(site)))  # a stage turned off needs no other option
