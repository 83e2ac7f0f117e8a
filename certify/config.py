"""Settings shared by the CLI and the service (environment variables prefixed ``CERTIFY_``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from certify.statement.spec_problem import Limits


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
    # Size limits of one certification; the library gets them as a plain Limits value.
    max_points: int = Field(Limits.max_points, gt=0, description="largest number N of data rows")
    max_model_points: int = Field(
        Limits.max_model_points,
        gt=0,
        description="most rows a GP is fitted on (gp.fit_points) or conditioned on "
        "(data.max_points)",
    )
    max_dimension: int = Field(Limits.max_dimension, gt=0, description="largest state dimension n")
    max_inputs: int = Field(Limits.max_inputs, gt=0, description="largest input dimension m")
    max_realizations: int = Field(Limits.max_realizations, gt=0, description="most draws")
    max_grid_points: int = Field(Limits.max_grid_points, gt=0, description="most grid points")
    max_restarts: int = Field(Limits.max_restarts, ge=0, description="most L-BFGS-B restarts")
    max_validation_starts: int = Field(
        Limits.max_validation_starts, ge=0, description="most random validation starts"
    )

    def limits(self) -> Limits:
        """The size limits as the plain value :func:`certify.statement.spec.parse_spec` takes."""
        return Limits(
            max_points=self.max_points,
            max_model_points=self.max_model_points,
            max_dimension=self.max_dimension,
            max_inputs=self.max_inputs,
            max_realizations=self.max_realizations,
            max_grid_points=self.max_grid_points,
            max_restarts=self.max_restarts,
            max_validation_starts=self.max_validation_starts,
        )

    @property
    def sqlite_path(self) -> Path:
        return self.data_dir / "certify.sqlite3"
