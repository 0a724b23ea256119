"""The ``closet`` command line (``closet.cli.main:app``)."""

from __future__ import annotations


def need_extra(extra: str, purpose: str) -> None:
    """Exit with status 2 and the install line unless the optional ``extra`` is installed; commands call it before
    they do any work (:mod:`closet.model.extras`)."""
    import typer

    from closet.model.extras import MissingExtra, require

    try:
        require(extra, purpose)
    except MissingExtra as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
