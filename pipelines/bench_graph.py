"""The view-graph benchmark of issue 13: COLMAP, pairwise scnet-sfm, and both with the
view-graph stage, on repeated-structure and mixed-landmark scenes, mapped with both mappers.

    nice python pipelines/bench_graph.py --work /tmp/bench_graph --rendered-seeds 0,1,2 \
        --street-seeds 0,1,2 --phototourism PHOTOS_DIR --strecha STRECHA_DIR \
        --pseudo sacre_coeur=SACRE_COEUR_DIR --pseudo-one-camera freiburg=FRAMES_DIR \
        --output outputs/bench_graph.md --docs docs/benchmarks.md

Scenes: ``--rendered-seeds`` doppelganger rings and ``--street-seeds`` streets of repeated facades,
rendered under ``--work`` (``scnet_sfm.data.doppelganger``), the Photo Tourism mix
``--phototourism`` (a folder of photos; the landmark of a photo is its name before the first
``_<digits>`` part, and cross-landmark pairs are wrong), every Strecha scene (images/ + gt.json)
under ``--strecha`` (every pair true), and photo collections without ground truth (``--pseudo
NAME=FOLDER``, one camera per photo; ``--pseudo-one-camera NAME=FOLDER`` for the frames of one
camera) labelled by COLMAP's own model of them (``graph_benchmark.pseudo_scene``: pairs sharing 15
points are true, poses are the model's). ``--collection`` adds one more scene: every image of the
Photo Tourism, Strecha and pseudo scenes in one database, one camera per image, where a pair across
two of them is wrong (``graph_benchmark.collection_scene``; not mapped). The library
(``scnet_sfm.graph_benchmark``) makes and caches the raw databases (ratio test and MNN), verifies a
fresh copy of each with every method (``colmap``, ``scnet``, ``scnet+graph``, ``colmap+graph``, and
the ``oracle``: COLMAP's less the pairs the labels call wrong), counts wrong and true pairs,
evaluates pose AUC@5 and maps each verified database with both pycolmap mappers, once per
``--mapping-seeds`` seed. Each (scene, matching, method) result is cached under ``<work>/results/``:
a re-run after a kill only does what is missing (``--fresh`` recomputes). Outputs: the table on
stdout and in ``--output``, the ``bench_graph`` section of ``--docs``, every figure in
``<work>/results.json``.
"""

import time
import zlib  # noqa: F401  (before pycolmap; see scnet_sfm/__init__.py)
from pathlib import Path

import click
import pycolmap

from scnet_sfm import baselines
from scnet_sfm import graph_benchmark as gb
from scnet_sfm.device import DEVICES, resolve_device
from scnet_sfm.errors import ScnetError
from scnet_sfm.model.weights import default_weights_path
from scnet_sfm.reconstruct import MAPPERS
from scnet_sfm.two_view import GeometryOptions

SECTION = "bench_graph"


def parse_seeds(values: tuple[str, ...]) -> list[int]:
    """``--rendered-seeds 0,1,2`` or repeated ``--rendered-seeds 0 --rendered-seeds 1``."""
    try:
        return [int(s) for value in values for s in value.replace(",", " ").split()]
    except ValueError as error:
        raise click.BadParameter(f"seeds must be integers: {error}") from None


@click.command()
@click.option(
    "--work",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="rendered scenes, raw databases, verified copies, models, per-result caches",
)
@click.option(
    "--rendered-seeds",
    "seeds",
    multiple=True,
    help="doppelganger ring seeds, comma-separated or repeated",
)
@click.option(
    "--street-seeds",
    "street_seeds",
    multiple=True,
    help="seeds of streets of repeated facades, comma-separated or repeated",
)
@click.option(
    "--phototourism",
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    help="folder of Photo Tourism photos of several landmarks",
)
@click.option(
    "--strecha",
    type=click.Path(file_okay=False, exists=True, path_type=Path),
    help="folder of Strecha scenes (images/ + gt.json each)",
)
@click.option(
    "--pseudo",
    "pseudo",
    multiple=True,
    metavar="NAME=FOLDER",
    help="photos labelled by COLMAP's own model of them, one camera per photo",
)
@click.option(
    "--pseudo-one-camera",
    "pseudo_one_camera",
    multiple=True,
    metavar="NAME=FOLDER",
    help="likewise, frames of one camera",
)
@click.option(
    "--collection",
    is_flag=True,
    help="also every Photo Tourism, Strecha and pseudo image together in one database",
)
@click.option(
    "--max-image-size",
    default=1024,
    show_default=True,
    help="longer side of the Photo Tourism photos (rendered and Strecha: full size)",
)
@click.option("--matching", "matchings", multiple=True, type=click.Choice(gb.MATCHINGS))
@click.option("--method", "methods", multiple=True, type=click.Choice(gb.METHODS))
@click.option("--mapper", "mappers", multiple=True, type=click.Choice(MAPPERS))
@click.option(
    "--mapping-seeds",
    default="0,1,2",
    show_default=True,
    help="random seeds of the mappers, each run on the same database (both vary run to run)",
)
@click.option(
    "--weights",
    type=click.Path(dir_okay=False, exists=True, path_type=Path),
    help="SC-Net weights (default: the shipped ones)",
)
@click.option("--device", type=click.Choice(DEVICES), default="auto")
@click.option("--threads", default=2, show_default=True, help="pycolmap / OpenCV threads")
@click.option("--seed", default=0, show_default=True, help="RANSAC seed of every method")
@click.option("--fresh", is_flag=True, help="recompute every result (raw databases are kept)")
@click.option(
    "--report-only", is_flag=True, help="tabulate the cached results only; compute nothing"
)
@click.option("--output", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--docs",
    type=click.Path(dir_okay=False, exists=True, path_type=Path),
    help=f"also replace the {SECTION} section of this page (docs/benchmarks.md)",
)
def main(
    work, seeds, street_seeds, phototourism, strecha, pseudo, pseudo_one_camera, collection,
    max_image_size, matchings, methods, mappers, mapping_seeds, weights, device, threads, seed,
    fresh, report_only, output, docs,
) -> None:  # fmt: skip
    """Benchmark the view-graph stage on every scene given."""
    start = time.perf_counter()
    try:
        options = gb.BenchOptions(
            work,
            weights or default_weights_path(),
            device,
            threads,
            GeometryOptions(random_seed=seed),
            matchings=matchings or gb.MATCHINGS,
            methods=methods or gb.METHODS,
            mappers=mappers or MAPPERS,
            mapping_seeds=tuple(parse_seeds((mapping_seeds,))),
        )
        if fresh:
            for path in (work / "results").glob("**/*.json"):
                path.unlink()
        scenes = [gb.rendered_scene(work, s, threads) for s in parse_seeds(seeds)]
        scenes += [gb.street_scene(work, s, threads) for s in parse_seeds(street_seeds)]
        if phototourism is not None:
            scenes.append(gb.phototourism_scene(phototourism, max_image_size, threads))
        if strecha is not None:
            scenes += gb.strecha_scenes(strecha, threads)
        scenes += gb.pseudo_scenes(pseudo, False, options, max_image_size)
        scenes += gb.pseudo_scenes(pseudo_one_camera, True, options, max_image_size)
        if collection:
            real = [scene for scene in scenes if scene.kind != "rendered"]
            scenes.append(gb.collection_scene(real, work, max_image_size, threads))
        if not scenes:
            raise click.UsageError(
                "no scene: give --rendered-seeds, --street-seeds, --phototourism, --strecha "
                "or --pseudo"
            )
        results = gb.run_benchmark(
            scenes, options, lambda line: click.echo(line, err=True), compute=not report_only
        )
    except ScnetError as error:
        raise click.ClickException(str(error)) from None
    header = (
        f"pycolmap {pycolmap.__version__}, CPU SIFT, {threads} threads, RANSAC seed {seed}, "
        f"SC-Net {options.weights.name if options.weights else 'shipped'} on "
        f"{resolve_device(device)}; this invocation {time.perf_counter() - start:.0f} s "
        f"({'a report of the cached results' if report_only else 'cached results reused'}); "
        f"graph stage source {', '.join(gb.graph_sources(results)) or '-'} (hashes of "
        "verify/graph.py + verify/__init__.py). "
        "wrong = verified pairs with inlier precision < 0.5 "
        "(rendered, Strecha, pseudo) or across landmarks (Photo Tourism) or scenes "
        "(collection), and rendered pairs that do not overlap; true kept = verified "
        "true pairs (renderer's pairs.json, every Strecha pair, same-landmark photos, pairs "
        "sharing 15 points in COLMAP's model of a pseudo scene) that are not wrong; both against "
        "COLMAP's on the same raw matches. graph cut = pairs the view-graph "
        "stage rejected (of them re-verified with the matches that agree with the graph); "
        "recovered = pairs pairwise verification rejected that the stage verified so; "
        "disputed = pairs two near-equal explanations of the graph decided differently "
        "(reported, decided as the heavier one; '-' in results cached before 2026-12-24). "
        "oracle = COLMAP's database less every pair the labels call wrong. "
        f"Each database mapped once per mapping seed ({mapping_seeds}): "
        "reg = registered images of the largest model (fewest-most over the seeds); err = "
        "camera-centre error after Sim(3) alignment, in ground-truth units: the median over the "
        "seeds of each model's median / the largest of any seed."
    )
    lines = gb.failures(results)
    text = f"{header}\n\n{gb.results_table(results)}"
    if lines:
        text += "\n\nNo model:\n" + "\n".join(f"- {line}" for line in lines)
    if docs is not None:
        baselines.replace_section(docs, SECTION, text)
    if output is not None:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(text + "\n")
    click.echo(text)


if __name__ == "__main__":
    main()
