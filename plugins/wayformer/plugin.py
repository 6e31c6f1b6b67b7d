"""Entry point of the built-in ``wayformer`` expert plugin."""

from apekit.hookspecs import hookimpl


def _create(**config):
    from apekit_plugins.wayformer.model import create_wayformer

    return create_wayformer(**config)


@hookimpl
def apekit_register_experts(registry) -> None:
    registry.register_expert("wayformer", _create, description="Wayformer (latent-query scene encoder), pure PyTorch")
