"""FastAPI dependencies: the service state."""

from __future__ import annotations

from fastapi import Request

from .state import ServiceState


def get_state(request: Request) -> ServiceState:
    return request.app.state.closet
