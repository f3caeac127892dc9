"""Benchmark `scnet-sfm verify` against pycolmap's geometric_verification on the same matches.

    python pipelines/bench_verify.py [--pairs 1000] [--memory-pairs 1000,10000] [--out DIR] \
        [--database NAME=PATH ...] [--real-presets small,paper] [--device cuda]

Makes raw-match databases with pycolmap's synthesizer (exhaustive pairs, 30 % outlier matches),
then, on CPU, times the ``colmap`` baseline (pycolmap's geometric_verification with the
estimation options verify uses, ``scnet_sfm.baselines``) and verify_database on copies of the
same database, for the ``small`` and ``paper`` presets (the shipped weights for ``small`` when the
package has them, else a randomly initialized model: the network's cost does not depend on its
weights). Peak RSS is measured in a fresh subprocess per run, so it is that run's own.
``--database NAME=PATH`` adds real raw-match databases (e.g. bench_graph's ratio and MNN
databases of Strecha): pairs/s of COLMAP and of verify with each of ``--real-presets``, the
share of pairs the cascade decided without the network, and verify's start-up (interpreter,
imports and loading the weights; pairs/s leave it out, as they leave out COLMAP's imports).
``--ranks N`` times ``torchrun --nproc-per-node N`` with one thread per rank against one
process with one thread, on the ``--pairs`` database and on each ``--database``.
``--device cuda`` runs SC-Net on the GPU in every verify row (the network of one batch overlaps
the CPU estimation of the previous one) and adds the GPU's peak memory; the table is the same.
"""

from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import click
import pycolmap
import torch

from scnet_sfm import baselines
from scnet_sfm.colmap import fresh_copy, open_read_only
from scnet_sfm.model import SCNet, SCNetConfig
from scnet_sfm.model.weights import default_weights_path, load_weights, save_weights
from scnet_sfm.two_view import GeometryOptions
from scnet_sfm.verify import VerifyOptions, VerifyRun, verify_database

ALL_THREADS = -1  # pycolmap's "every core", as VerifyRun's default num_threads gives verify


def device_name(device: str) -> str:
    return torch.cuda.get_device_name() if device == "cuda" else "the CPU"


def images_for_pairs(pairs: int) -> int:
    """Smallest n with n (n - 1) / 2 >= pairs (exhaustive matching)."""
    return math.ceil((1 + math.sqrt(1 + 8 * pairs)) / 2)


def make_database(path: Path, pairs: int, points: int = 400) -> Path:
    if path.exists():
        return path
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = images_for_pairs(pairs)
    options.num_points3D = points
    options.inlier_match_ratio = 0.7
    options.camera_has_prior_focal_length = True
    options.match_config = pycolmap.SyntheticDatasetMatchConfig.EXHAUSTIVE
    partial = path.with_suffix(".partial")
    partial.unlink(missing_ok=True)
    with pycolmap.Database.open(partial) as database:
        pycolmap.synthesize_dataset(options, database)
        database.clear_two_view_geometries()
    partial.rename(path)
    return path


def preset_weights(preset: str, folder: Path) -> Path:
    shipped = default_weights_path()
    if (
        preset == "small"
        and shipped is not None
        and load_weights(shipped).config == SCNetConfig.preset("small")
    ):
        return shipped
    torch.manual_seed(0)
    return save_weights(SCNet(SCNetConfig.preset(preset)), folder / f"random-{preset}.safetensors")


def run_method(method: str, database: Path, weights: str | None, device: str) -> dict:
    """One timed run in this process (called in a subprocess by ``measure``); on CUDA also
    the GPU's peak memory."""
    start = time.perf_counter()
    if method == "colmap":
        baselines.colmap_verification(database, GeometryOptions(), ALL_THREADS)
        pairs = None
    else:
        report = verify_database(
            database,
            VerifyOptions(weights=Path(weights)),
            VerifyRun(device=device, backup=False, progress=False),
        )
        pairs = report.pairs_verified + report.pairs_rejected
    # Loading the weights is start-up (``main`` adds it there), not throughput.
    loading = 0.0 if method == "colmap" else report.network_seconds
    return {
        "loading_seconds": loading,
        "decisive": None if method == "colmap" else report.pairs_decisive,
        "seconds": time.perf_counter() - start - loading,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "pairs": pairs,
        # verify runs the view-graph stage by default; its share of the time (issue 13).
        "graph_seconds": None if method == "colmap" else report.graph_seconds,
        "peak_gpu_mb": torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else None,
    }


def memory_cell(result: dict) -> str:
    """Peak RSS in MB, and the GPU's peak after a slash where the run used one."""
    gpu = result["peak_gpu_mb"]
    return f"{result['peak_rss_mb']:.0f}" + ("" if gpu is None else f" / {gpu:.0f}")


def graph_share(result: dict) -> str:
    """The view-graph stage's seconds and share of the run, e.g. ``1.2 (3 %)``."""
    seconds = result["graph_seconds"]
    return f"{seconds:.1f} ({100 * seconds / result['seconds']:.0f} %)"


def measure(method: str, source: Path, work: Path, weights: Path | None, device: str) -> dict:
    target = work / f"{method}-{source.name}"
    fresh_copy(source, target)
    # The launch time goes with the case: the subprocess counts its start-up from it.
    case = [method, str(target), weights and str(weights), device, time.time()]
    args = [sys.executable, __file__, "--case", json.dumps(case)]
    result = subprocess.run(args, capture_output=True, text=True, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def real_match_rows(
    databases: tuple[str, ...], work: Path, presets: tuple[str, ...], device: str
) -> list[str]:
    """A table row per ``NAME=PATH`` raw-match database: COLMAP's pairs/s and verify's for each
    preset, the share of pairs the cascade decided without the network (the first preset's
    run), verify's start-up and its view-graph stage."""
    lines = [
        "| database | pairs | COLMAP pairs/s | "
        + " | ".join(f"verify ({p}) pairs/s | ratio to COLMAP" for p in presets)
        + " | without the network | verify start-up s | view-graph stage s |",
        "|---|---|---|" + "---|---|" * len(presets) + "---|---|---|",
    ]
    for entry in databases:
        name, _, path = entry.partition("=")
        source = work / f"real-{name}.db"
        fresh_copy(Path(path), source)
        with open_read_only(source) as reader:
            pairs = len(reader.num_matches())
        colmap_rate = pairs / measure("colmap", source, work, None, device)["seconds"]
        runs = [measure("scnet", source, work, preset_weights(p, work), device) for p in presets]
        rates = "".join(
            f" {pairs / run['seconds']:.1f} | {pairs / run['seconds'] / colmap_rate:.2f} |"
            for run in runs
        )
        lines.append(
            f"| {name} | {pairs} | {colmap_rate:.1f} |{rates} "
            f"{100 * runs[0]['decisive'] / pairs:.0f} % | {runs[0]['startup_seconds']:.2f} | "
            f"{graph_share(runs[0])} |"
        )
        click.echo(lines[-1], err=True)
    return lines


def timed_verify(database: Path, work: Path, weights: Path, ranks: int) -> dict:
    """A whole `verify` command on a fresh copy, one thread per process (``ranks`` > 1:
    under torchrun); its own report (rank 0's covers the job) and the wall time."""
    target = work / f"ranks{ranks}-{database.name}"
    fresh_copy(database, target)
    launcher = ["-m", "torch.distributed.run", "--nproc-per-node", str(ranks)] if ranks > 1 else []
    command = [sys.executable, *launcher, "-m", "scnet_sfm.cli", "verify", str(target)]
    command += ["--weights", str(weights), "--device", "cpu", "--num-threads", "1"]
    command += ["--json", "--quiet", "--no-backup"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, check=True, env=env)
    report = json.loads(result.stdout)
    report["wall_seconds"] = time.perf_counter() - start
    return report


def rank_rows(databases: dict[str, Path], work: Path, weights: Path, ranks: int) -> list[str]:
    """A row per database: one process with one thread against ``ranks`` torchrun ranks with
    one thread each (pairs/s from the run's own timer: weights, scoring, commit, graph)."""
    lines = [
        f"| database | pairs | 1 process, 1 thread: pairs/s | {ranks} ranks, 1 thread each: "
        "pairs/s | speed-up | wall s (1 / ranks) |",
        "|---|---|---|---|---|---|",
    ]
    for name, database in databases.items():
        one, many = (timed_verify(database, work, weights, n) for n in (1, ranks))
        rate = [(r["pairs_verified"] + r["pairs_rejected"]) / r["seconds"] for r in (one, many)]
        lines.append(
            f"| {name} | {one['pairs_total']} | {rate[0]:.2f} | {rate[1]:.2f} | "
            f"{rate[1] / rate[0]:.2f}x | {one['wall_seconds']:.0f} / {many['wall_seconds']:.0f} |"
        )
        click.echo(lines[-1], err=True)
    return lines


@click.command()
@click.option("--pairs", default=1000, show_default=True, help="pairs for the speed comparison")
@click.option(
    "--memory-pairs",
    default="1000,10000",
    show_default=True,
    help="database sizes for the memory check (small preset)",
)
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=Path("outputs/bench_verify"),
    show_default=True,
)
@click.option(
    "--database",
    "databases",
    multiple=True,
    metavar="NAME=PATH",
    help="a raw-match database of real images to time as well (repeatable)",
)
@click.option(
    "--real-presets",
    default="small,paper",
    show_default=True,
    help="presets timed on each --database",
)
@click.option(
    "--ranks",
    default=0,
    show_default=True,
    help="also time torchrun with this many ranks against one process (0: not)",
)
@click.option(
    "--device",
    type=click.Choice(["cpu", "cuda"]),
    default="cpu",
    show_default=True,
    help="SC-Net's device in verify (COLMAP's verification runs on the CPU either way)",
)
@click.option("--case", hidden=True)
def main(
    pairs: int,
    memory_pairs: str,
    out: Path,
    databases: tuple[str, ...],
    real_presets: str,
    ranks: int,
    device: str,
    case: str | None,
) -> None:
    if case:
        method, database, weights, device, launched = json.loads(case)
        # Interpreter start and imports, up to this line: verify's, and the few of this
        # benchmark's own (click, the COLMAP baseline), which slightly overstate it.
        imports = time.time() - launched
        measured = run_method(method, Path(database), weights, device)
        # What the timed run leaves out, up to verify's first pair: imports and the weights.
        measured["startup_seconds"] = imports + measured.pop("loading_seconds")
        print(json.dumps(measured))
        return
    out.mkdir(parents=True, exist_ok=True)
    source = make_database(out / f"raw-{pairs}.db", pairs)
    lines = [
        f"SC-Net on {device_name(device)}, {torch.get_num_threads()} CPU threads; {pairs} pairs "
        "of a synthetic scene (400 points, 30 % outlier matches); memory: peak RSS MB, and "
        "on a GPU / its peak MB",
        "",
        "| method | seconds | pairs/s | ratio to COLMAP | peak RSS MB | view-graph stage s |",
        "|---|---|---|---|---|---|",
    ]
    colmap = measure("colmap", source, out, None, device)
    colmap_rate = pairs / colmap["seconds"]
    lines.append(
        f"| pycolmap geometric_verification | {colmap['seconds']:.1f} | "
        f"{colmap_rate:.1f} | 1.00 | {memory_cell(colmap)} | - |"
    )
    for preset in ("small", "paper"):
        result = measure("scnet", source, out, preset_weights(preset, out), device)
        rate = result["pairs"] / result["seconds"]
        lines.append(
            f"| scnet-sfm verify ({preset}) | {result['seconds']:.1f} | {rate:.1f} | "
            f"{rate / colmap_rate:.2f} | {memory_cell(result)} | {graph_share(result)} |"
        )
        click.echo(lines[-1], err=True)
    lines += [
        "",
        "| pairs in database | verify (small) peak RSS MB | seconds | view-graph stage s |",
        "|---|---|---|---|",
    ]
    for size in (int(s) for s in memory_pairs.split(",")):
        database = make_database(out / f"raw-{size}.db", size, points=200)
        result = measure("scnet", database, out, preset_weights("small", out), device)
        lines.append(
            f"| {size} | {memory_cell(result)} | {result['seconds']:.0f} | {graph_share(result)} |"
        )
        click.echo(lines[-1], err=True)
    if databases:
        presets = tuple(real_presets.split(","))
        lines += ["", *real_match_rows(databases, out, presets, device)]
    if ranks > 1:
        named = {f"synthetic {pairs}": source}
        named |= {n: Path(p) for n, _, p in (entry.partition("=") for entry in databases)}
        lines += ["", *rank_rows(named, out, preset_weights("small", out), ranks)]
    table = "\n".join(lines)
    (out / "table.md").write_text(table + "\n")
    click.echo(table)


if __name__ == "__main__":
    main()
