"""Optional bearer API keys with scopes. Keys are held as sha256 digests and compared in constant time
(``hmac.compare_digest`` against every configured key, no early exit). Missing or unknown key: 401 with
``WWW-Authenticate: Bearer``; a known key without the route's scope: 403. No keys configured: open."""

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


def require(scope: str):
    """A dependency enforcing ``scope`` (``admin`` holds every scope)."""

    async def check(request: Request, cred: HTTPAuthorizationCredentials | None = Security(bearer_scheme)) -> str | None:
        store: KeyStore = request.app.state.closet.keys
        if not store.enabled:
            return None
        if cred is None or not cred.credentials:
            raise ApiError(401, "missing API key: send 'Authorization: Bearer <key>'", field="authorization",
                           headers=_challenge())
        key = store.match(cred.credentials)
        if key is None:
            raise ApiError(401, "invalid API key", field="authorization", headers=_challenge("invalid_token"))
        if scope not in key.scopes and "admin" not in key.scopes:
            raise ApiError(403, f"this API key lacks the {scope!r} scope", field="authorization",
                           headers=_challenge("insufficient_scope"))
        return key.name

    check.__name__ = f"require_{scope}"
    return check
