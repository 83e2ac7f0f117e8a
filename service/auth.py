"""Bearer-token authentication: tokens known only by their SHA-256, compared in constant time.

Roles: ``submit`` may create jobs and read or cancel its own jobs and certificates; ``admin``
may do everything, delete included. With ``no_auth`` (loopback only, see
:meth:`service.settings.ServiceSettings.check`) every caller is the admin ``anonymous``.
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass

from service.problems import AuthRequiredError, ForbiddenError
from service.settings import Role, TokenEntry, token_digest


@dataclass(frozen=True)
class Principal:
    """Who is calling: a stable non-secret identity and a role."""

    identity: str
    role: Role

    @property
    def is_admin(self) -> bool:
        return self.role == "admin"

    def require_admin(self) -> None:
        if not self.is_admin:
            raise ForbiddenError("this needs an admin token")


ANONYMOUS = Principal("anonymous", "admin")


class Authenticator:
    def __init__(self, tokens: tuple[TokenEntry, ...], no_auth: bool = False) -> None:
        self._tokens = tokens
        self.no_auth = no_auth

    def authenticate(self, token: str | None) -> Principal:
        """The principal of a bearer token (None = no Authorization header)."""
        if self.no_auth:
            return ANONYMOUS
        if not token:
            raise AuthRequiredError("send Authorization: Bearer <token>")
        digest = token_digest(token)
        match: TokenEntry | None = None
        for entry in self._tokens:  # every entry is compared: the time does not tell which
            if hmac.compare_digest(entry.digest, digest):
                match = entry
        if match is None:
            raise AuthRequiredError("the bearer token is not valid")
        return Principal(match.identity, match.role)
