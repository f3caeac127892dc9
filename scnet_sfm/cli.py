"""Command line: a thin click layer over the public functions of scnet_sfm."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import click

from . import __version__
from .colmap_io import DatabaseError
from .config import ConfigError
from .model.weights import WeightsError

# ValueError covers invalid option values (VerifyOptions, GeometryOptions) raised in the library.
USER_ERRORS: tuple[type[Exception], ...] = (ConfigError, WeightsError, DatabaseError, ValueError)


def user_errors(command):
    """Turn the errors a user can act on into one line on stderr and exit code 1."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except USER_ERRORS as error:
            raise click.ClickException(str(error)) from None

    return wrapper


@click.group()
@click.version_option(__version__, prog_name="scnet-sfm")
def main() -> None:
    """SC-Net verification of COLMAP matches, mapping, training and evaluation."""


@main.command("model-info")
@click.option("--preset", default="small", show_default=True, help="paper or small")
@click.option("--weights", type=click.Path(dir_okay=False), help="a .safetensors file instead")
@user_errors
def model_info(preset: str, weights: str | None) -> None:
    """Print a model's configuration and parameter count."""
    from .model import SCNet, SCNetConfig
    from .model.weights import load_weights

    model = load_weights(weights) if weights else SCNet(SCNetConfig.preset(preset))
    for key, value in model.config.to_dict().items():
        click.echo(f"{key}: {value}")
    click.echo(f"parameters: {sum(p.numel() for p in model.parameters()):,}")


@main.command()
@click.argument("database", type=click.Path(path_type=Path))
@click.option(
    "--weights", type=click.Path(path_type=Path), help="SC-Net weights (default: shipped)"
)
@click.option(
    "--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True
)
@click.option(
    "--batch-size", default=16, show_default=True, help="pairs per forward pass and transaction"
)
@click.option(
    "--mode",
    type=click.Choice(["hybrid", "threshold"]),
    default="hybrid",
    show_default=True,
    help="hybrid: SC-Net prunes, pycolmap's RANSAC decides; threshold: logit > cut",
)
@click.option(
    "--logit-threshold", default=0.0, show_default=True, help="inlier cut (threshold mode)"
)
@click.option("--prune-threshold", default=-2.0, show_default=True, help="keep cut (hybrid mode)")
@click.option("--min-inliers", default=15, show_default=True, help="fewer inliers: no geometry")
@click.option(
    "--max-error", default=4.0, show_default=True, help="RANSAC error threshold in pixels"
)
@click.option("--overwrite", is_flag=True, help="re-verify pairs this tool already verified")
@click.option("--dry-run", is_flag=True, help="report what would be written, write nothing")
@click.option("--no-backup", is_flag=True, help="do not copy the database before changing it")
@click.option("--output", type=click.Path(path_type=Path), help="write into a new copy instead")
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON")
@click.option("--quiet", is_flag=True, help="no progress bar")
@user_errors
def verify(
    database: Path,
    weights,
    device,
    batch_size,
    mode,
    logit_threshold,
    prune_threshold,
    min_inliers,
    max_error,
    overwrite,
    dry_run,
    no_backup,
    output,
    as_json,
    quiet,
) -> None:
    """Verify the raw matches of a COLMAP DATABASE with SC-Net; write two-view geometries."""
    from .geometry import GeometryOptions
    from .verify import VerifyOptions, verify_database

    options = VerifyOptions(
        weights=weights,
        device=device,
        batch_size=batch_size,
        mode=mode,
        logit_threshold=logit_threshold,
        prune_threshold=prune_threshold,
        geometry=GeometryOptions(min_num_inliers=min_inliers, max_error_px=max_error),
        overwrite=overwrite,
        dry_run=dry_run,
        backup=not no_backup,
        output=output,
        progress=not quiet and not as_json,
    )
    report = verify_database(database, options)
    click.echo(json.dumps(report.to_dict(), indent=2) if as_json else report.summary())


if __name__ == "__main__":
    main()
