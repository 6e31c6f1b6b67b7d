"""The ``apekit train`` / ``eval`` / ``predict`` commands: a YAML run configuration
(:mod:`~apekit.commands.config_file`), a checkpoint with its configuration
(:mod:`~apekit.commands.checkpoint`), and one module per command. Everything they run is the
bench's code (:mod:`apekit.bench.runner`, :mod:`apekit.bench.report`) and
:func:`apekit.training.fit_ape`. Reference: ``docs/cli.md``.
"""


def add_commands(sub) -> None:
    """Register ``train``, ``eval`` and ``predict`` on the ``apekit`` sub-parsers."""
    from apekit.commands.eval import add_eval_command
    from apekit.commands.predict import add_predict_command
    from apekit.commands.train import add_train_command

    add_train_command(sub)
    add_eval_command(sub)
    add_predict_command(sub)
