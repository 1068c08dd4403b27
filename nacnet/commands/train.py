"""``nacnet train``: train NACNet from a config (see ``docs/training.md``)."""

from __future__ import annotations

import argparse
import json
import warnings

HELP = "train NACNet from a config file (stage 1 / stage 2, resumable, DDP via torchrun)"

_EPILOG = """\
The config is resolved as: defaults <- CONFIG (a YAML path or a shipped config name) <- key=value
overrides with dotted keys, e.g.

  nacnet train --config cpu-stage1
  nacnet train --config cpu-stage1 train.steps=200 model.dim=64 train.lr=3e-4
  nacnet train --config cpu-stage2 train.init_from=runs/cpu-stage1/best.pt
  nacnet train --config my.yaml --out runs/exp1 --resume
  nacnet train --config cpu-campaign --nproc 2      # 2 DDP processes (both cores of a CPU)
  torchrun --nproc_per_node=2 -m nacnet train --config cpu-stage1 train.device=cpu

Values are YAML scalars (3e-4, true, null, [1, 2]); unknown keys are errors. Strings may use
${VAR} / ${VAR:-default} environment variables (data roots: NACNET_SHARED_DATA, NACNET_DATA;
run folders: NACNET_RUNS). The run folder (train.out_dir, or --out) receives config.yaml
(resolved), last.pt (every train.checkpoint_every steps, atomic), best.pt (best validation
train.select_metric), weights.pt (final model, loadable with nacnet.load_pretrained),
metrics.jsonl, summary.json, train.log and TensorBoard events (tb/).
--resume continues exactly from last.pt (model, optimizer, lr schedule, step/data position,
RNG states). Use --print-config to see the resolved config without training.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from nacnet.config import list_configs

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = _EPILOG + f"\nShipped configs: {', '.join(list_configs()) or 'none'}.\n"
    parser.add_argument(
        "--config",
        "-c",
        required=False,
        default=None,
        metavar="CONFIG",
        help="YAML config file or shipped config name (e.g. cpu-stage1)",
    )
    parser.add_argument(
        "overrides", nargs="*", metavar="key=value", help="config overrides with dotted keys (e.g. train.lr=3e-4)"
    )
    parser.add_argument("--out", default=None, metavar="DIR", help="run folder (overrides train.out_dir)")
    parser.add_argument("--resume", action="store_true", help="continue the run in the output folder from its last.pt")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config as YAML and exit")
    parser.add_argument(
        "--nproc",
        type=int,
        default=1,
        metavar="N",
        help="train with N DistributedDataParallel processes on this machine (starts "
        "torchrun --standalone --nproc_per_node=N; sets OMP_WAIT_POLICY=PASSIVE "
        "unless set). On a dedicated 2-core CPU, --nproc 2 with the CPU configs' "
        "one thread per process is the fastest layout measured (docs/training.md); "
        "default 1",
    )


def _launch_ddp(args: argparse.Namespace) -> int:
    """Re-run this command under ``torch.distributed.run`` with ``args.nproc`` processes."""
    import os
    import subprocess
    import sys

    if "RANK" in os.environ or "LOCAL_RANK" in os.environ:
        raise ValueError(
            f"--nproc {args.nproc}: this process already runs under torchrun "
            f"(RANK={os.environ.get('RANK')}); use either torchrun or --nproc, not both"
        )
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc_per_node={args.nproc}",
        "-m",
        "nacnet",
        "train",
    ]
    if args.config is not None:
        cmd += ["--config", str(args.config)]
    if args.out is not None:
        cmd += ["--out", str(args.out)]
    if args.resume:
        cmd.append("--resume")
    cmd += list(args.overrides)
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return subprocess.call(cmd, env=env)


def run(args: argparse.Namespace) -> int:
    import yaml

    from nacnet.config import load_config

    # a deprecated config key is the user's to fix: show its warning (Python hides
    # DeprecationWarnings raised in library code by default)
    warnings.filterwarnings("default", message=r"config key .* is deprecated", category=DeprecationWarning)

    if args.nproc < 1:
        raise ValueError(f"--nproc must be at least 1, got {args.nproc}")
    if args.nproc > 1 and not args.print_config:
        if args.config is None and not args.resume:
            raise ValueError("--config is required (a YAML file or a shipped config name, e.g. cpu-stage1)")
        load_config(args.config, args.overrides) if args.config is not None else None  # errors before spawning
        return _launch_ddp(args)
    if args.config is None and not args.resume:
        raise ValueError("--config is required (a YAML file or a shipped config name, e.g. cpu-stage1)")
    if args.config is None:  # --resume alone: the run folder's saved config
        if args.out is None:
            raise ValueError("--resume without --config needs --out DIR (the run folder to continue)")
        from pathlib import Path

        saved = Path(args.out) / "config.yaml"
        if not saved.is_file():
            raise FileNotFoundError(f"no {saved} to resume from; pass --config")
        conf = load_config(saved, args.overrides)
    else:
        conf = load_config(args.config, args.overrides)
    if args.out is not None:
        conf["train"]["out_dir"] = str(args.out)
    if args.print_config:
        print(yaml.safe_dump(conf, sort_keys=False, default_flow_style=None), end="")
        return 0
    from nacnet.training import train

    summary = train(conf, out_dir=args.out, resume=args.resume)
    import os

    if int(os.environ.get("RANK", "0")) == 0:
        keep = ("steps", "wall_time_s", "pairs_per_s", "num_skipped", "best", "weights", "out_dir")
        print(json.dumps({k: summary.get(k) for k in keep}, indent=2))
    return 0
