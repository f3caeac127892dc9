"""Benchmark SC-Net forward passes: per-pair time, peak memory, FLOPs.

    python pipelines/bench_model.py [--device cpu|cuda] [--output table.md]

Each (preset, batch, N) case runs in a fresh subprocess so its peak resident memory (CPU) is
its own; on CUDA, peak memory is torch.cuda.max_memory_allocated. CPU memory is the process's
peak RSS, Python and torch included (about 300 MB of it before any model). Times are medians of
``--repeats`` forward passes after one warm-up, divided by the batch size.
"""

from __future__ import annotations

import json
import resource
import statistics
import subprocess
import sys
import time

import click
import torch
from torch.utils.flop_counter import FlopCounterMode

from scnet_sfm.model import SCNet, SCNetConfig

PRESETS = ("small", "paper")
SIZES = (1000, 2000, 4000)
BATCHES = (1, 16)


def run_case(
    preset: str, batch: int, n: int, device: str, dtype: str, repeats: int, threads: int
) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = SCNet(SCNetConfig.preset(preset)).to(device).eval()
    corr = torch.rand(batch, n, 4, device=device) * 2 - 1
    autocast = torch.autocast(device_type=device, dtype=torch.bfloat16, enabled=dtype == "bf16")
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    with torch.inference_mode(), autocast:
        for _ in range(repeats + 1):
            start = time.perf_counter()
            model(corr)
            if device == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - start)
    if device == "cuda":
        peak_mb = torch.cuda.max_memory_allocated() / 2**20
    else:  # the whole process's peak resident set (KiB on Linux): what a user would see
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "ms_per_pair": 1000 * statistics.median(times[1:]) / batch,
        "peak_mb": peak_mb,
    }


def flops_per_pair(preset: str, n: int = 2000) -> float:
    """FLOPs of one forward pass for one pair (torch.utils.flop_counter: matmuls and convs)."""
    model = SCNet(SCNetConfig.preset(preset)).eval()
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        model(torch.rand(1, n, 4) * 2 - 1)
    return counter.get_total_flops()


def case_in_subprocess(preset, batch, n, device, dtype, repeats, threads) -> dict:
    case = [preset, batch, n, device, dtype, repeats, threads]
    args = [sys.executable, __file__, "--case", json.dumps(case)]
    result = subprocess.run(args, capture_output=True, text=True, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


@click.command()
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("--repeats", default=3, show_default=True)
@click.option(
    "--threads", default=torch.get_num_threads(), show_default=True, help="CPU threads for torch"
)
@click.option("--output", type=click.Path(dir_okay=False), help="also write the table here")
@click.option("--case", hidden=True, help="internal: run one case and print JSON")
def main(device: str, repeats: int, threads: int, output: str | None, case: str | None) -> None:
    if case:
        print(json.dumps(run_case(*json.loads(case))))
        return
    dtypes = ["fp32", "bf16"] if device == "cuda" else ["fp32"]
    lines = [
        f"Device: {torch.cuda.get_device_name() if device == 'cuda' else 'CPU'} "
        f"({threads} threads), torch {torch.__version__}",
        "",
        "| preset | dtype | FLOPs/pair @2000 | "
        + " | ".join(f"B={b} N={n} ms/pair (MB)" for b in BATCHES for n in SIZES)
        + " |",
        "|---|---|---|" + "---|" * (len(BATCHES) * len(SIZES)),
    ]
    for preset in PRESETS:
        gflops = flops_per_pair(preset) / 1e9
        for dtype in dtypes:
            cells = []
            for batch in BATCHES:
                for n in SIZES:
                    r = case_in_subprocess(preset, batch, n, device, dtype, repeats, threads)
                    cells.append(f"{r['ms_per_pair']:.1f} ({r['peak_mb']:.0f})")
                    click.echo(f"{preset} {dtype} B={batch} N={n}: {cells[-1]}", err=True)
            lines.append(f"| {preset} | {dtype} | {gflops:.1f} G | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    click.echo(table)
    if output:
        with open(output, "w") as handle:
            handle.write(table + "\n")


if __name__ == "__main__":
    main()
