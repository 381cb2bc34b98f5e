"""The camera a collected dataset was rendered from, as its meta/unilact.json records it."""

from __future__ import annotations

from pathlib import Path


def training_camera(dataset: str | Path) -> dict | None:
    """{"name", "resolution"} of the camera a `unilact collect` dataset was rendered from (its
    meta/unilact.json), None for a dataset that does not record one."""
    import json

    meta = Path(dataset) / "meta" / "unilact.json"
    collect = json.loads(meta.read_text()).get("collect", {}) if meta.is_file() else {}
    if collect.get("camera") is None or collect.get("resolution") is None:
        return None
    return {"name": collect["camera"], "resolution": int(collect["resolution"])}
