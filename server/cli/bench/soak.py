"""`liverscan bench soak`: a lab day in one studio, N autonomous scans started through the API.

Starts the whole studio (20 Hz loop, viser UI with no browser, REST API on uvicorn) on the data
folder, then for each scan: `POST /api/scans` with seed `--seed + k`, polls
`GET /api/scans/current` until it ends and reads its report from `GET /api/scans/{id}`. After
each scan it records the process's resident memory (after a garbage collection) and the loop's
ticks and missed ticks (`GET /api/health`). The first `--warmup` scans load the models and the
compiled kernels; growth is measured from the end of the warm-up.

Every scan writes its session and scan record into the data folder: run it on a copy of the
library. With `--log FILE` each scan is appended to FILE as one JSON line as it ends, so a run
that is stopped (Ctrl-C, `--minutes`) still leaves its figures; the summary covers the scans
done. `--compare-cli K` then runs the first K seeds as `liverscan scan --no-record` does (a
fresh simulator each) and reports where the studio's success differs from the CLI's.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
import tracemalloc
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

from server.errors import InvalidArgument

POLL_S = 0.5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `liverscan bench soak`."""
    parser.add_argument("--scans", type=int, default=200, help="scans to run (default 200)")
    parser.add_argument(
        "--warmup", type=int, default=3, help="scans before memory growth is counted (default 3)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the first scan (default 0)")
    parser.add_argument("--placement", default="A", help="phantom placement (default A)")
    parser.add_argument("--strategy", default="A", choices=["A", "B", "C", "D"], type=str.upper)
    parser.add_argument(
        "--seg-model", default="", help="segmentation model id ('' = the enBIP model's; 'truth')"
    )
    parser.add_argument(
        "--minutes",
        type=float,
        default=0.0,
        help="start no scan after this many minutes (0 = no limit); the summary covers the "
        "scans done",
    )
    parser.add_argument("--log", default="", help="append one JSON line per scan to this file")
    parser.add_argument(
        "--scan-timeout",
        type=float,
        default=900.0,
        metavar="S",
        help="stop a scan that has not ended after S seconds (counted as an error; default 900)",
    )
    parser.add_argument(
        "--compare-cli",
        type=int,
        default=0,
        metavar="K",
        help="afterwards run the first K seeds as `liverscan scan --no-record` and compare",
    )
    parser.add_argument(
        "--tracemalloc",
        action="store_true",
        help="trace Python allocations from the end of the warm-up and report the lines that "
        "grew most (slows the scans)",
    )
    parser.add_argument(
        "--malloc-trim",
        action="store_true",
        help="after each scan also hand the C heap's free pages back to the OS (glibc "
        "malloc_trim) and report the resident memory then (rss_trimmed_mb): growth that this "
        "removes is heap fragmentation, not memory held",
    )


def rss_mb() -> float:
    """Resident memory of this process (VmRSS), MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def malloc_trim() -> bool:
    """Return the C heap's free pages to the OS (glibc); False where there is no glibc."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        return bool(ctypes.CDLL(name).malloc_trim(0)) if name else False
    except (OSError, AttributeError):
        return False


def _call(base: str, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(
        base + path, data=data, method=method, headers={"Content-Type": "application/json"}
    )
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return json.loads(r.read())
    except urllib.error.HTTPError as exc:
        detail = exc.read().decode(errors="replace")
        try:
            detail = json.loads(detail).get("detail", detail)
        except ValueError:
            pass
        raise RuntimeError(f"{method} {path}: {exc.code} {detail}") from None


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the soak and return its figures."""
    from server.dataroot import DataRoot
    from server.studio import StudioConfig, start_studio

    if not 1 <= args.scans <= 10000 or not 0 <= args.warmup < args.scans:
        raise InvalidArgument("use --scans in [1, 10000] and --warmup in [0, scans)")
    data = Path(args.data)
    if not DataRoot(data).enbip_models():
        raise InvalidArgument(
            f"no trained enBIP model under {data}: build the default library with "
            "`liverscan bootstrap` (and soak on a copy of it)"
        )
    log_file = open(args.log, "a") if args.log else None
    running = start_studio(StudioConfig(data_root=data), port=8480, api_port=8490)
    base = running.api_url
    t_start = time.time()
    rows: list[dict[str, Any]] = []
    errors: list[str] = []
    snap0: Any = None
    top: list[str] = []
    interrupted = ""
    try:
        health = _call(base, "GET", "/api/health")
        ticks0, missed0 = health["ticks"], health["missed_ticks"]
        for k in range(args.scans):
            if args.minutes > 0 and time.time() - t_start > 60.0 * args.minutes:
                interrupted = f"--minutes {args.minutes:g} reached"
                break
            seed = args.seed + k
            t0 = time.time()
            row: dict[str, Any] = {"scan": k, "seed": seed}
            try:
                started = _call(
                    base,
                    "POST",
                    "/api/scans",
                    {
                        "placement": args.placement,
                        "strategy": args.strategy,
                        "seed": seed,
                        "seg_model": args.seg_model,
                    },
                )
                rec = _wait(base, started["id"], args.scan_timeout)
                report = rec.get("report") or {}
                row.update(
                    id=rec["id"],
                    outcome=rec.get("outcome"),
                    success=bool(report.get("success", False)),
                    message=rec.get("message", ""),
                )
                if rec.get("outcome") == "error":
                    errors.append(f"scan {k} (seed {seed}): {rec.get('message')}")
            except (RuntimeError, OSError, TimeoutError) as exc:
                row.update(outcome="error", success=False, message=str(exc))
                errors.append(f"scan {k} (seed {seed}): {exc}")
            gc.collect()
            health = _call(base, "GET", "/api/health")
            row.update(
                wall_s=round(time.time() - t0, 2),
                rss_mb=round(rss_mb(), 1),
                ticks=health["ticks"] - ticks0,
                missed=health["missed_ticks"] - missed0,
            )
            if args.malloc_trim:
                malloc_trim()
                row["rss_trimmed_mb"] = round(rss_mb(), 1)
            ticks0, missed0 = health["ticks"], health["missed_ticks"]
            rows.append(row)
            print(
                f"soak {k + 1}/{args.scans} seed {seed}: {row['outcome']} "
                f"success={row['success']} rss {row['rss_mb']} MB missed {row['missed']}/"
                f"{row['ticks']} ({row['wall_s']} s)",
                file=sys.stderr,
                flush=True,
            )
            if log_file is not None:
                log_file.write(json.dumps(row) + "\n")
                log_file.flush()
            if args.tracemalloc and k + 1 == args.warmup:
                tracemalloc.start(8)
                snap0 = tracemalloc.take_snapshot()
        if snap0 is not None:
            gc.collect()
            diff = tracemalloc.take_snapshot().compare_to(snap0, "traceback")
            top = [
                f"{d.size_diff / 1024:+.0f} KiB {d.count_diff:+d} blocks: "
                # the allocating line first, then its callers (a traceback runs oldest first)
                + " < ".join(
                    f"{Path(f.filename).name}:{f.lineno}" for f in list(d.traceback)[::-1][:4]
                )
                for d in diff[:15]
            ]
            tracemalloc.stop()
    except KeyboardInterrupt:
        interrupted = "interrupted"
    finally:
        running.stop()
        if log_file is not None:
            log_file.close()
    out = summarize(rows, warmup=args.warmup, errors=errors)
    out.update(
        scans_asked=args.scans,
        placement=args.placement,
        strategy=args.strategy,
        wall_s=round(time.time() - t_start, 1),
        load_avg=[round(v, 2) for v in os.getloadavg()],
        stopped_early=interrupted,
    )
    if top:
        out["tracemalloc_top_growth"] = top
    if args.compare_cli > 0 and rows:
        out |= compare_with_cli(data, rows[: args.compare_cli], args)
    return out


def _wait(base: str, scan_id: str, timeout_s: float) -> dict[str, Any]:
    """The scan's record once it ended; past the timeout the scan is stopped and waited for
    (so the next one can start), and a TimeoutError raised."""
    deadline = time.time() + timeout_s
    stopped = False
    while True:
        cur = _call(base, "GET", "/api/scans/current")
        if cur.get("id") == scan_id and cur.get("state") == "finished":
            rec = dict(_call(base, "GET", f"/api/scans/{scan_id}"))
            if stopped:
                raise TimeoutError(
                    f"scan {scan_id} did not end within {timeout_s:.0f} s; stopped "
                    f"({rec.get('outcome')})"
                )
            return rec
        if not stopped and time.time() > deadline:
            try:
                _call(base, "POST", "/api/scans/stop")
            except RuntimeError:
                pass  # it ended meanwhile
            stopped = True
        time.sleep(POLL_S)


def summarize(rows: list[dict[str, Any]], *, warmup: int, errors: list[str]) -> dict[str, Any]:
    """The soak's figures from its per-scan rows."""
    n = len(rows)
    rss = np.array([r["rss_mb"] for r in rows], dtype=float)
    missed = np.array([r["missed"] for r in rows], dtype=float)
    ticks = np.array([r["ticks"] for r in rows], dtype=float)
    after = rss[warmup - 1] if 0 < warmup <= n else (rss[0] if n else np.nan)
    tail = rows[warmup:]
    slope = np.nan
    if len(tail) >= 3:
        slope = float(np.polyfit(np.arange(len(tail)), [r["rss_mb"] for r in tail], 1)[0])
    half = n // 2

    def per100(m: np.ndarray) -> float:
        return round(100.0 * float(m.sum()) / len(m), 2) if len(m) else float("nan")

    def frac(m: np.ndarray, t: np.ndarray) -> float:
        return round(float(m.sum() / t.sum()), 4) if t.sum() > 0 else float("nan")

    return {
        "scans": n,
        "successes": sum(bool(r["success"]) for r in rows),
        "success_rate": round(sum(bool(r["success"]) for r in rows) / n, 3) if n else None,
        "outcomes": {o: sum(r["outcome"] == o for r in rows) for o in {r["outcome"] for r in rows}},
        "errors": errors,
        "warmup_scans": warmup,
        "rss_mb_first": float(rss[0]) if n else None,
        "rss_mb_after_warmup": float(after) if n else None,
        "rss_mb_end": float(rss[-1]) if n else None,
        "rss_mb_max": float(rss.max()) if n else None,
        "rss_growth_mb_after_warmup": round(float(rss[-1] - after), 1) if n else None,
        "rss_mb_per_scan_after_warmup": round(slope, 3) if np.isfinite(slope) else None,
        **_trimmed(rows, warmup),
        "missed_ticks_per_100_scans": per100(missed),
        "missed_ticks_per_100_scans_first_half": per100(missed[:half]),
        "missed_ticks_per_100_scans_second_half": per100(missed[half:]),
        "missed_fraction_first_half": frac(missed[:half], ticks[:half]),
        "missed_fraction_second_half": frac(missed[half:], ticks[half:]),
        "ticks": int(ticks.sum()),
        "missed_ticks": int(missed.sum()),
        "per_scan": rows,
    }


def compare_with_cli(data: Path, rows: list[dict[str, Any]], args: argparse.Namespace) -> Any:
    """Run the same seeds as `liverscan scan --no-record` does; report the disagreements."""
    from server.pipelines.scan_runner import ScanRunConfig, run_scan

    cli: list[bool] = []
    for row in rows:
        report = run_scan(
            data,
            ScanRunConfig(
                strategy=args.strategy,
                placement=args.placement,
                seed=row["seed"],
                record=False,
                seg_model=args.seg_model or None,
            ),
        )
        cli.append(bool(report.success))
        print(f"cli seed {row['seed']}: success={report.success}", file=sys.stderr, flush=True)
    studio = [bool(r["success"]) for r in rows]
    return {
        "cli_compared": len(cli),
        "cli_successes": sum(cli),
        "studio_successes_same_seeds": sum(studio),
        "cli_disagreements": [
            r["seed"] for r, c in zip(rows, cli, strict=True) if r["success"] != c
        ],
    }


def _trimmed(rows: list[dict[str, Any]], warmup: int) -> dict[str, Any]:
    """Resident memory after `malloc_trim` (with --malloc-trim): after warm-up, end, growth."""
    trimmed = [r["rss_trimmed_mb"] for r in rows if "rss_trimmed_mb" in r]
    if len(trimmed) != len(rows) or not rows:
        return {}
    # as `summarize` counts it: a soak stopped early (--minutes) may end inside its warm-up
    after = trimmed[warmup - 1] if 0 < warmup <= len(trimmed) else trimmed[0]
    return {
        "rss_trimmed_mb_after_warmup": after,
        "rss_trimmed_mb_end": trimmed[-1],
        "rss_trimmed_growth_mb_after_warmup": round(trimmed[-1] - after, 1),
    }
