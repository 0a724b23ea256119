"""``closet``: the command line. Sub-commands live in their own modules and import heavy parts lazily."""

from __future__ import annotations

import typer

from . import train as train_cmd
from .animate import animate
from .body import app as body_app
from .calibrate import calibrate
from .serve import serve

app = typer.Typer(help="CloSET: clothed humans as point clouds on a body surface (train, export, serve).",
                  no_args_is_help=True, add_completion=False, rich_markup_mode=None)  # plain click help: flags without metavars
app.add_typer(body_app, name="body")
app.command(name="train")(train_cmd.train)
app.command(name="eval")(train_cmd.evaluate)
app.command(name="eval-compare")(train_cmd.eval_compare)
app.command(name="export")(train_cmd.export)
app.command(name="fit-outfit")(train_cmd.fit_outfit)
app.command(name="ablate")(train_cmd.ablate)
app.command(name="fit-eval")(train_cmd.fit_eval)
app.command(name="serve")(serve)
app.command(name="animate")(animate)
app.command(name="calibrate")(calibrate)

try:  # sub-apps that arrive with later parts of the pipeline
    from .data import app as data_app

    app.add_typer(data_app, name="data")
except ImportError:  # pragma: no cover
    pass

if __name__ == "__main__":  # pragma: no cover
    app()
