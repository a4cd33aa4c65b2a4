"""The viewer: GET /viewer (a page that registers two clouds through this API and draws them),
its static files (three.js vendored from npm, see service/api/viewer/package.json) and the
shipped example pairs it offers. Public, like health: the page asks for the API key itself."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from .errors import ApiError
from .examples import error_responses
from .routing import response_example
from .schemas import ExampleList

STATIC_DIR = Path(__file__).parent / "viewer" / "static"
SIDES = ("source", "target")

router = APIRouter(tags=["viewer"])


def example_folders() -> dict[str, Path]:
    """The shipped example pairs by name (folders of amr.examples with source.npy and target.npy)."""
    root = Path(str(files("amr.examples")))
    return {folder.name: folder for folder in sorted(root.iterdir())
            if all((folder / f"{side}.npy").is_file() for side in SIDES)}


def _summary(folder: Path) -> str:
    readme = folder / "README.md"
    title = readme.read_text().splitlines()[0] if readme.is_file() else folder.name
    return title.lstrip("# ").strip()


@router.get("/viewer", include_in_schema=False)
async def viewer_page() -> FileResponse:
    return FileResponse(STATIC_DIR / "viewer.html", media_type="text/html")


EXAMPLE_LISTING = {"examples": [{"name": "bunny", "summary": "Example pair: two Stanford Bunny range scans",
                                 "files": {side: f"/viewer/examples/bunny/{side}.npy" for side in SIDES}}]}


@router.get("/viewer/examples", response_model=ExampleList, summary="The example pairs the viewer offers",
            responses={200: response_example(EXAMPLE_LISTING)})
async def examples() -> dict:
    return {"examples": [{"name": name, "summary": _summary(folder),
                          "files": {side: f"/viewer/examples/{name}/{side}.npy" for side in SIDES}}
                         for name, folder in example_folders().items()]}


@router.get("/viewer/examples/{name}/{file_name}", summary="A cloud of an example pair (.npy)",
            response_class=FileResponse,
            responses={200: response_example("(the .npy file's bytes)", "application/octet-stream"),
                       **error_responses(404, 422)})
async def example_file(name: str, file_name: str) -> FileResponse:
    folder = example_folders().get(name)
    if folder is None or file_name not in {f"{side}.npy" for side in SIDES}:
        raise ApiError(404, "example_not_found", f"no example file {name}/{file_name}; GET /viewer/examples "
                       "lists them")
    return FileResponse(folder / file_name, media_type="application/octet-stream", filename=f"{name}_{file_name}")


def mount_static(app) -> None:
    app.mount("/viewer/static", StaticFiles(directory=STATIC_DIR), name="viewer-static")
