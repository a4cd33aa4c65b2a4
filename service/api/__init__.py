"""The HTTP service: a FastAPI app over the bundle runtime, served by uvicorn (`amr serve`).

See docs/API.md for the routes, the settings (AMR_* environment variables) and examples.
"""

from .app import create_app
from .settings import ApiSettings

__all__ = ["ApiSettings", "create_app"]
