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
