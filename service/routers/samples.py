"""/v1/samples: the repository's sample clouds (sample_clouds/*.ply with *.json sidecars)."""
from __future__ import annotations

import json
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

from .. import library
from ..deps import OwnerDep, StateDep
from ..errors import ApiError
from ..schemas import Sample, SampleList, error_responses

router = APIRouter(prefix="/samples", tags=["samples"])


def _samples(root: Path) -> dict[str, Path]:
    if not root.is_dir():
        return {}
    formats = set(library.cloud_formats())
    return {p.name: p for p in sorted(root.iterdir())
            if p.is_file() and p.suffix.lstrip(".").lower() in formats and not p.name.startswith(".")}


def _sidecar(path: Path) -> dict:
    side = path.with_suffix(".json")
    try:
        data = json.loads(side.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {"value": data}


@router.get("", response_model=SampleList, summary="Sample clouds offered for a try",
            responses=error_responses(401))
def list_samples(state: StateDep, owner: OwnerDep):
    items = []
    for name, p in _samples(state.settings.samples_dir).items():
        meta = _sidecar(p)
        desc = meta.get("description") if isinstance(meta.get("description"), str) else None
        items.append(Sample(name=name, format=p.suffix.lstrip(".").lower(), bytes=p.stat().st_size,
                            description=desc, meta=meta, url=f"/v1/samples/{name}"))
    return SampleList(items=items)


@router.get("/{name}", response_class=FileResponse, summary="Download one sample cloud",
            responses={200: {"description": "The cloud file"}, **error_responses(401, 404)})
def get_sample(name: str, state: StateDep, owner: OwnerDep):
    p = _samples(state.settings.samples_dir).get(name)
    if p is None:
        raise ApiError(404, "not_found", f"no sample cloud named {name!r}; see /v1/samples")
    return FileResponse(p, media_type=library.media_type(p.suffix.lstrip(".").lower()), filename=name)
