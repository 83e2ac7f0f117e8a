"""Settings shared by the CLI and the service (environment variables prefixed ``CERTIFY_``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """One place for deployment settings; flags of ``certify serve`` override them."""

    model_config = SettingsConfigDict(env_prefix="CERTIFY_", extra="ignore")

    data_dir: Path = Field(Path("certify-data"), description="store, keys and certificates")
    database_url: str | None = Field(None, description="default: SQLite in the data dir")
    signing_key: Path | None = Field(None, description="PEM path of the signing key")
    api_tokens: str = Field("", description="comma-separated role:token (submit, admin)")
    dask_scheduler: str | None = Field(None, description="Dask scheduler address")
    workers: int = Field(1, ge=1, description="concurrent certification jobs")
    n_jobs: int | None = Field(None, description="Monte-Carlo worker processes per job")

    @property
    def sqlite_path(self) -> Path:
        return self.data_dir / "certify.sqlite3"
