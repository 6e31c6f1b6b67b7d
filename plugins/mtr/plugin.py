"""Entry point of the built-in ``mtr`` expert plugin."""

from apekit.hookspecs import hookimpl


def _create(**config):
    from apekit_plugins.mtr.model import create_mtr

    return create_mtr(**config)


@hookimpl
def apekit_register_experts(registry) -> None:
    registry.register_expert("mtr", _create, description="MTR (motion transformer), pure PyTorch")
