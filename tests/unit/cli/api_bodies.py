"""The API's answers for the CLI's test APIs, each built through the API's own response model
(:mod:`fusemap.api_models`), so what a test serves is a document the real API could send."""

from __future__ import annotations

from fusemap.api_models import Evaluation, FrameCounts, JobCreated, JobDetail, MapObjectList, ObjectMapDocument


def dump(model) -> dict:
    return model.model_dump(mode="json", by_alias=True)


def created(job_id: str) -> dict:
    return dump(JobCreated(id=job_id, state="queued", url=f"/v1/jobs/{job_id}"))


def job(job_id: str, state: str, fused: int, total: int | None, source: str = "office:5", error: str | None = None,
        stage_seconds: dict | None = None, has_ground_truth: bool = True) -> dict:
    kind = "live" if source == "live" else "synthetic" if ":" in source and "/" not in source else "sequence"
    ended = state in ("completed", "degraded", "failed", "cancelled")
    return dump(JobDetail(id=job_id, source=source, source_kind=kind, mode="fused+propsel", options={}, state=state,
                          created=1000.0, started=1001.0, finished=1010.0 if ended else None,
                          frames=FrameCounts(total=total, sent=fused, fused=fused, integrated=fused),
                          stage_seconds_per_frame=stage_seconds or {}, late_branches={}, error=error,
                          has_ground_truth=has_ground_truth, workers={"detector2d": 1, "detector3d": 1}))


def objects(rows: list[dict], complete: bool) -> dict:
    return dump(MapObjectList(objects=rows, count=len(rows), complete=complete, total=len(rows)))


def object_map(entries: list[dict], class_list: list[str], frames: int) -> dict:
    return dump(ObjectMapDocument(objects=entries, class_list=class_list, complete=True, frames=frames))


def evaluation(scores: dict, frames: int) -> dict:
    return dump(Evaluation(**scores, complete=True, frames=frames))
