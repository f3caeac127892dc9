"""Command line: a thin click layer over the public functions of scnet_sfm."""

from __future__ import annotations

import functools

import click

from . import __version__
from .config import ConfigError
from .model.weights import WeightsError

USER_ERRORS: tuple[type[Exception], ...] = (ConfigError, WeightsError)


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
