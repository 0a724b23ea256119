"""Optional bearer API keys with scopes. Keys are held as sha256 digests and compared in constant time
(``hmac.compare_digest`` against every configured key, no early exit). Missing or unknown key: 401 with
``WWW-Authenticate: Bearer``; a known key without the route's scope: 403. No keys configured: open.

Routes whose resources belong to a key (animation jobs) take the caller itself (:func:`caller`): its name,
an ``owner`` id derived from the key's digest (stable for the key, unique among keys, never the key) and
whether it holds ``admin``."""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass

from fastapi import Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .errors import ApiError
from .settings import ApiKey

bearer_scheme = HTTPBearer(
    auto_error=False,
    scheme_name="bearer",
    bearerFormat="API key",
    description="`Authorization: Bearer <API key>`. Only enforced when the server is started with API keys "
                "(`--api-key`, `CLOSET_API_KEYS` or `api_keys` in the config); scopes: infer, read, metrics, admin.",
)


@dataclass(frozen=True)
class _Key:
    name: str
    digest: bytes
    scopes: frozenset[str]

    @property
    def owner(self) -> str:
        """The id that resources made with this key are stored under (32 hex digits)."""
        return hashlib.sha256(b"closet.owner\0" + self.digest).hexdigest()[:32]


@dataclass(frozen=True)
class Caller:
    """Who is calling a route that has owners: the key's name, its owner id, and whether it is an admin."""

    name: str
    owner: str
    admin: bool


class KeyStore:
    def __init__(self, keys: list[ApiKey]):
        self._keys = [_Key(k.name, k.digest(), frozenset(k.scopes)) for k in keys]

    @property
    def enabled(self) -> bool:
        return bool(self._keys)

    def match(self, presented: str) -> _Key | None:
        d = hashlib.sha256(presented.encode("utf-8", "surrogatepass")).digest()
        found = None
        for k in self._keys:  # always walk every key: timing does not depend on which one matched
            if hmac.compare_digest(d, k.digest):
                found = k
        return found


def _challenge(error: str | None = None) -> dict[str, str]:
    value = 'Bearer realm="closet"'
    if error:
        value += f', error="{error}"'
    return {"WWW-Authenticate": value}


def authorise(request: Request, cred: HTTPAuthorizationCredentials | None, scopes: tuple[str, ...]) -> _Key | None:
    """The caller's key when it holds one of ``scopes`` (or ``admin``); None when the server has no keys."""
    store: KeyStore = request.app.state.closet.keys
    if not store.enabled:
        return None
    if cred is None or not cred.credentials:
        raise ApiError(401, "missing API key: send 'Authorization: Bearer <key>'", field="authorization",
                       headers=_challenge())
    key = store.match(cred.credentials)
    if key is None:
        raise ApiError(401, "invalid API key", field="authorization", headers=_challenge("invalid_token"))
    if not (set(scopes) & key.scopes) and "admin" not in key.scopes:
        raise ApiError(403, f"this API key lacks the {' or '.join(repr(s) for s in scopes)} scope",
                       field="authorization", headers=_challenge("insufficient_scope"))
    return key


def require(scope: str):
    """A dependency enforcing ``scope`` (``admin`` holds every scope)."""

    async def check(request: Request, cred: HTTPAuthorizationCredentials | None = Security(bearer_scheme)) -> str | None:
        key = authorise(request, cred, (scope,))
        return None if key is None else key.name

    check.__name__ = f"require_{scope}"
    return check


def caller(*scopes: str):
    """A dependency enforcing any of ``scopes`` (or ``admin``) that answers the :class:`Caller` (None when
    the server has no keys: then every caller sees everything)."""

    async def check(request: Request, cred: HTTPAuthorizationCredentials | None = Security(bearer_scheme)) -> Caller | None:
        key = authorise(request, cred, scopes)
        return None if key is None else Caller(key.name, key.owner, "admin" in key.scopes)

    check.__name__ = "caller_" + "_".join(scopes)
    return check
