"""``hrsg train [--data FILE ...] [--scenario NAME] --out model.pt``: offline PINN pretraining.

Training data: historian exports (``--data``, read through the historian reader with
``--tags`` or ``FILE.tags.toml``; the true leak from ``FILE.truth.csv`` when present, else 0)
and/or a simulated scenario (``--scenario``, default ``training`` when no ``--data`` is given,
``--hours`` long). The PINN's physics: the paper's parameters, a fitted model file
(``--model``, from ``hrsg fit``), or ``--fit`` to identify them from the training data first
(``pipeline.identify``, physics only) together with the valve curve. Then Adam over
rollout windows (``pipeline.pinn.train``), with a progress bar on stderr, and a checkpoint
carrying the config, the data hashes and the training report.
"""

from __future__ import annotations

import argparse
import hashlib
import shlex
import sys
import time
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

from pipeline.errors import ConfigError, InputError, UsageError

NAME = "train"
HELP = "offline PINN pretraining (training scenario or historian exports) -> checkpoint"
DESCRIPTION = (
    "Pretrain the PINN gain network (3 x 12 tanh, outputs Kp, Ki, Kff in their safe ranges) "
    "with Adam on tracking + mu * physics residual over closed-loop rollout windows. Data: "
    "--data historian exports and/or a simulated --scenario (default: the training "
    "scenario). The checkpoint carries its config and the SHA-256 of every data set. The "
    "defaults are CI-sized (1 h, 20 epochs); the paper used 120 h and 10,000 epochs."
)

ALIASES = {"T_sh_out": "T_sh_out", "u_cmd_kg_s": "u_cmd"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", metavar="FILE", action="append", default=[],
                   help="historian export to train on (repeatable)")
    p.add_argument("--tags", metavar="MAP.toml",
                   help="tag map for --data (default: FILE.tags.toml beside each file)")
    p.add_argument("--scenario", metavar="NAME", default=None,
                   help="simulate this scenario for training data (default: training, when "
                        "no --data is given)")
    p.add_argument("--hours", type=float, default=1.0,
                   help="hours of the scenario to simulate (default 1)")
    p.add_argument("--epochs", type=int, default=20, help="passes over the data (default 20)")
    p.add_argument("--batch", type=int, default=128, help="windows per Adam step (default 128)")
    p.add_argument("--lr", type=float, default=1e-2, help="Adam learning rate (default 0.01)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the scenario, the weights and the shuffling (default 0)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--model", type=Path, metavar="MODEL.toml",
                   help="fitted model file (hrsg fit): parameters and valve curve")
    g.add_argument("--fit", action="store_true",
                   help="identify the model parameters and valve curve from the training "
                        "data first")
    p.add_argument("--config", type=Path, metavar="PINN.toml",
                   help="PinnConfig fields (top level or a [pinn] table)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="set one PinnConfig field, e.g. --set spray_delay_s=10 (repeatable)")
    p.add_argument("--init", type=Path, metavar="MODEL.pt",
                   help="continue from this checkpoint's weights (and config)")
    p.add_argument("--out", required=True, type=Path, metavar="MODEL.pt",
                   help="checkpoint to write")


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _config(args: argparse.Namespace, base: Any) -> Any:
    """The PinnConfig: base (defaults or --init), then --config, then --set."""
    from pipeline.pinn.config import PinnConfig

    data: dict[str, Any] = base.as_dict()
    if args.config is not None:
        try:
            doc = tomllib.loads(args.config.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"invalid TOML: {exc}", file=str(args.config)) from None
        table = doc.get("pinn", doc)
        if "params" in table:
            data["params"] = {**data["params"], **table["params"]}
        data.update({k: v for k, v in table.items() if k != "params"})
    for item in args.set:
        if "=" not in item:
            raise UsageError(f"--set wants KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        data[k.strip()] = _parse_value(v.strip())
    try:
        return PinnConfig.from_dict(data)
    except (ValueError, TypeError) as exc:
        where = str(args.config) if args.config is not None else None
        raise ConfigError(f"PINN config: {exc}", file=where) from None


def _progress(quiet: bool, what: str) -> tuple[Any, Any]:
    """(callback(done, total, text), bar) on stderr: rich on a terminal, lines otherwise."""
    if quiet:
        return (lambda done, total, text="": None), None
    if sys.stderr.isatty():
        from rich.console import Console
        from rich.progress import BarColumn, TextColumn, TimeElapsedColumn
        from rich.progress import Progress as RichProgress

        bar = RichProgress(TextColumn("{task.description:<34}"), BarColumn(),
                           TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(),
                           console=Console(stderr=True), transient=True)
        bar.start()
        task = bar.add_task(what, total=1)

        def cb(done: int, total: int, text: str = "") -> None:
            bar.update(task, completed=done, total=total,
                       description=f"{what} {text}".strip())

        return cb, bar
    state = {"last": -1.0}

    def plain(done: int, total: int, text: str = "") -> None:
        pct = 100.0 * done / max(total, 1)
        if pct - state["last"] >= 10.0 or done >= total:
            state["last"] = pct
            print(f"hrsg train: {what} {done}/{total} {text}".rstrip(), file=sys.stderr,
                  flush=True)

    return plain, None


def _read_file(path: str, tags: str | None) -> tuple[Any, Any, Any, Any, float]:
    """(signals, t_ns, values, quality, period_s) of a whole historian export."""
    import numpy as np

    from pipeline.historian import default_tagmap_for, load_tagmap, open_historian

    tagmap = load_tagmap(tags) if tags else default_tagmap_for(path)
    ts, vs, qs = [], [], []
    with open_historian(path, tagmap, required=("T_sh_out", "T_dsh_out", "u_cmd", "T_gt",
                                                "m_steam")) as reader:
        signals = reader.signals
        for b in reader.iter_batches(max_ticks=16384):
            if len(b):
                ts.append(b.t_ns)
                vs.append(b.values)
                qs.append(b.quality)
    if not ts:
        raise InputError("no ticks in the file", file=path)
    return (signals, np.concatenate(ts), np.concatenate(vs), np.concatenate(qs),
            float(tagmap.source.period_s))


def _truth_leak(path: str, t_ns: Any) -> Any:
    """The true leak on the ticks from FILE.truth.csv, or None when there is none."""
    import numpy as np
    import pandas as pd

    truth = Path(path + ".truth.csv")
    if not truth.is_file():
        truth = Path(path).with_suffix(".truth.csv")
    if not truth.is_file():
        return None
    try:
        df = pd.read_csv(truth, usecols=["t_ns", "leak_kg_s"])
    except (ValueError, OSError) as exc:
        raise InputError(f"truth file unreadable: {exc}", file=str(truth)) from None
    return np.interp(t_ns.astype(float), df["t_ns"].to_numpy(float),
                     df["leak_kg_s"].to_numpy(float))


def _sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def run(args: argparse.Namespace) -> int:
    if args.epochs < 0 or args.batch < 1 or not args.lr > 0 or not args.hours > 0:
        raise UsageError("--epochs >= 0, --batch >= 1, --lr > 0 and --hours > 0 are required")
    import numpy as np
    import torch

    from pipeline.pinn import checkpoint
    from pipeline.pinn.config import PinnConfig
    from pipeline.pinn.data import series_from_sim, series_from_ticks
    from pipeline.pinn.series import F, Series, U
    from pipeline.pinn.train import TrainOptions, train

    torch.set_num_threads(1)
    quiet = bool(getattr(args, "quiet", False))
    init = checkpoint.load(args.init) if args.init is not None else None
    cfg: PinnConfig = _config(args, init.config if init else PinnConfig())
    scenario = args.scenario or (None if args.data else "training")

    # --- data ----------------------------------------------------------------------------
    series: list[Series] = []
    ticks: list[tuple[Any, Any, Any, Any]] = []  # for --fit
    spray: list[tuple[Any, Any]] = []  # (demand, valve flow) for the valve fit
    record: list[dict[str, Any]] = []
    for path in args.data:
        signals, t_ns, values, quality, period = _read_file(path, args.tags)
        leak = _truth_leak(path, t_ns)
        s = series_from_ticks(signals, values, quality, leak, period, params=cfg.params,
                              T_spray_default_c=cfg.T_spray_default_c,
                              setpoint_c=cfg.setpoint_c)
        series.append(s)
        ticks.append((signals, t_ns, values, quality))
        if "m_spray" in signals:
            j = list(signals).index("m_spray")
            spray.append((s.values[:, U], values[:, j] - s.values[:, F]))
        record.append({"kind": "file", "name": Path(path).name, "file_sha256":
                       _sha256_file(path), "sha256": s.sha256(), "rows": len(s),
                       "leak_from_truth": leak is not None})
    if scenario is not None:
        from pipeline.scenarios import simulate_scenario

        cb, bar = _progress(quiet, f"simulating {scenario}")
        try:
            sim = simulate_scenario(scenario, hours=args.hours, seed=args.seed,
                                    progress=lambda d, t: cb(d, t))
        finally:
            if bar is not None:
                bar.stop()
        s = series_from_sim(sim)
        series.append(s)
        names = tuple(sim.measured)
        vals = np.column_stack([sim.measured[k] for k in names])
        ticks.append((names, sim.t_ns, vals, np.zeros(vals.shape, dtype=np.int8)))
        spray.append((s.values[:, U], sim.measured["m_spray"] - s.values[:, F]))
        record.append({"kind": "scenario", "name": scenario, "hours": args.hours,
                       "seed": args.seed, "sha256": s.sha256(), "rows": len(s)})
    periods = {s.period_s for s in series}
    if len(periods) != 1:
        raise InputError(f"training data of different tick periods: {sorted(periods)} s")
    cfg = replace(cfg, period_s=periods.pop())

    # --- the PINN's physics ----------------------------------------------------------------
    model_note = "paper defaults"
    if args.model is not None:
        from pipeline.identify import load_model

        fm = load_model(args.model)
        cfg = replace(cfg, params=fm.params)
        if fm.valve is not None:
            cfg = replace(cfg, valve_demand=tuple(fm.valve.demand),
                          valve_flow=tuple(fm.valve.flow))
        model_note = f"model file {args.model}"
    elif args.fit:
        cfg = _fit(cfg, ticks, spray, quiet)
        model_note = "identified from the training data"

    # --- train -----------------------------------------------------------------------------
    cb, bar = _progress(quiet, "training")
    t0 = time.perf_counter()
    try:
        net, report = train(
            cfg, series,
            TrainOptions(epochs=args.epochs, batch_windows=args.batch, lr=args.lr,
                         seed=args.seed),
            net=init.net if init else None,
            progress=lambda e, n, x: cb(e, n, f"loss {x:.4g}"),
        )
    except ValueError as exc:
        raise InputError(str(exc)) from None
    finally:
        if bar is not None:
            bar.stop()
    wall = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {**report.as_dict(), "seed": args.seed, "lr": args.lr, "batch": args.batch,
            "model": model_note, "command": "hrsg " + shlex.join(sys.argv[1:]),
            "wall_s": wall}
    checkpoint.save(args.out, net, cfg, data=record, train=meta)
    first = report.loss_history[0] if report.loss_history else float("nan")
    print(f"hrsg train: {report.rows} rows, {report.windows} windows, {report.epochs} epochs "
          f"({report.steps} steps, {wall:.1f} s): loss {first:.4g} -> {report.final_loss:.4g} "
          f"(tracking {report.final_tracking:.4g}, physics {report.final_physics:.4g}); "
          f"max |theta| {report.weight_max_abs:.3f}; wrote {args.out} "
          f"({args.out.stat().st_size} bytes)")
    return 0


def _fit(cfg: Any, ticks: list[tuple[Any, Any, Any, Any]], spray: list[tuple[Any, Any]],
         quiet: bool) -> Any:
    """Identify the paper's parameters (pipeline.identify, physics only) on the first data
    set and fit the valve curve on all demand/flow pairs."""
    import numpy as np

    from pipeline.identify import FitOptions, NarxOptions, fit_ticks
    from pipeline.pinn.data import fit_valve

    signals, t_ns, values, quality = ticks[0]
    if not quiet:
        print("hrsg train: identifying the model parameters", file=sys.stderr, flush=True)
    res = fit_ticks(signals, t_ns, values, quality,
                    FitOptions(narx=NarxOptions(enabled=False), fit_valve=False,
                               T_spray_default_c=cfg.T_spray_default_c))
    cfg = replace(cfg, params=res.model.params)
    if spray:
        u = np.concatenate([a for a, _ in spray])
        q = np.concatenate([b for _, b in spray])
        try:
            v = fit_valve(u, q, cfg.u_max_kg_s)
        except ValueError:
            return cfg
        cfg = replace(cfg, valve_demand=v.demand, valve_flow=v.flow)
    return cfg
