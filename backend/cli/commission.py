"""`piezo-console commission`: measure a stage and write its profile, a simulated one in
simulated time, or an axis of a running console (`--url`) in place."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from backend.cli import common
from backend.cli.common import UsageError, load_plant, print_json_or_table


def commission_live(args: argparse.Namespace) -> int:
    """Commission an axis of a running console (`--url`): the console runs the job; progress
    is printed as each fit comes; Ctrl-C cancels it (drives to zero, the model before kept)."""
    from backend.client import ConsoleClient, ConsoleError

    for flag, value in (
        ("--plant", args.plant),
        ("--out", args.out),
        ("--data-dir", args.data_dir),
    ):
        if value is not None:
            raise UsageError(
                f"{flag} is for a simulated stage; with --url the console writes the profile "
                "in its own data directory"
            )
    token = common.token()
    client = ConsoleClient(args.url, token=token, client_id="piezo-console commission")
    calls = client.axis(args.axis) if args.axis else client
    try:
        client.acquire()
        job = calls.commission(wait=False)
        shown = 0
        while job["state"] == "running":
            time.sleep(0.25)
            job = calls.commission_status()
            for step in job["steps"][shown:]:
                values = ", ".join(
                    f"{k} {m['value']:.4g} +/- {m['uncertainty']:.2g} {m['unit']}"
                    + (" (nominal)" if m.get("source", "measured") != "measured" else "")
                    for k, m in step["values"].items()
                )
                print(f"  {step['step']}: {values}", file=sys.stderr, flush=True)
            shown = len(job["steps"])
    except KeyboardInterrupt:
        calls.commission_cancel()
        print("piezo-console: commissioning cancelled", file=sys.stderr)
        return 1
    except ConsoleError as exc:
        print(f"piezo-console: {exc}", file=sys.stderr)
        return 1
    finally:
        client.close()
    print_json_or_table(job, args.json, f"{job['state']}: {job['message']}")
    return 0 if job["state"] == "done" else 1


def commission(args: argparse.Namespace) -> int:
    if args.url is not None:
        return commission_live(args)
    if args.axis is not None:
        raise UsageError("--axis names an axis of a running console: give --url too")
    from backend.control.commissioning import CommissioningError
    from backend.scenario.commission import commission_plant

    params = load_plant(args.plant)
    if args.out is not None:
        out = Path(args.out)
    else:
        data_dir, _whence = common.data_dir(args.data_dir)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        stem = Path(args.plant).stem if args.plant else "sim"
        out = data_dir / "profiles" / f"{stem}-{stamp}.toml"
    if out.exists() and not args.force:
        raise UsageError(f"--out {out}: exists (give --force to replace it)")
    if not out.parent.is_dir():
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"--out {out}: {exc.strerror}") from None

    def say(step: str, values: dict[str, Any]) -> None:
        shown = ", ".join(
            f"{k} {m.value:.4g} +/- {m.uncertainty:.2g} {m.unit}"
            + (" (nominal)" if m.source != "measured" else "")
            for k, m in values.items()
        )
        print(f"  {step}: {shown}", file=sys.stderr, flush=True)

    name = f"simulator, plant {args.plant}" if args.plant else "simulator, the reference plant"
    try:
        profile = commission_plant(params, args.seed, stage_name=name, progress=say)
    except CommissioningError as exc:
        print(f"piezo-console: commissioning failed, nothing written: {exc}", file=sys.stderr)
        return 1
    profile.save(out)
    v = profile.validation
    lines = [
        f"commissioned {name} in {profile.stage_time_s:.1f} s of stage time; profile: {out}",
        f"  validation, {v['moves']} random moves: nominal model median "
        f"{v['nominal_median_s']:.3f} s "
        f"({v['nominal_settled']} settled), commissioned {v['commissioned_median_s']:.3f} s "
        f"({v['commissioned_settled']} settled): the controller uses the "
        f"{profile.model} model",
    ]
    lines += [
        f"  {k:<40} {m.value:12.5g} +/- {m.uncertainty:<10.2g} {m.unit}"
        + (f"  (nominal: {m.reason})" if m.source != "measured" else "")
        for k, m in profile.measured.items()
    ]
    result = {
        "profile": str(out),
        "stage_time_s": profile.stage_time_s,
        "model": profile.model,
        "validation": v,
        "measured": {k: m.as_dict() for k, m in profile.measured.items()},
    }
    print_json_or_table(result, args.json, "\n".join(lines))
    return 0


def register(sub: Any) -> None:
    com = sub.add_parser(
        "commission",
        help="measure a stage and write its profile (a simulated stage in simulated time, or "
        "an axis of a running console with --url)",
        description="Measure the stage (the VCM's identification on its bench, then rest, "
        "breakaway ramps, coil steps and PZT pulses on the stage, each fitted with its "
        "uncertainty), validate the measured model against the nominal one on random moves, "
        "and write the profile (TOML). Use it with `serve --profile FILE`, `profile = ` in "
        "console.toml, or `scenario ... --profile FILE`. With --url, an axis of a running "
        "console is commissioned in place (its stage: simulated, emulator or board; the VCM's "
        "bench identification is not made there): the console writes the profile in its data "
        "directory and builds the axis's controller on it if validation finds it no worse.",
    )
    com.add_argument(
        "--url", help="a running console, e.g. http://127.0.0.1:8000 (token: PIEZO_CONSOLE_TOKEN)"
    )
    com.add_argument("--axis", help="with --url: the axis (default: the console's first)")
    com.add_argument("--plant", metavar="FILE", help="plant parameter file (TOML) to simulate")
    com.add_argument(
        "--out",
        metavar="FILE",
        help="where to write the profile (default: the data directory's profiles/)",
    )
    com.add_argument("--data-dir", help="the data directory (as for serve)")
    com.add_argument("--force", action="store_true", help="replace --out if it exists")
    com.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    com.add_argument("--json", action="store_true", help="print one JSON object")
    com.set_defaults(run=commission)
