"""Synthesis models and their proposals: list the stored models (metrics, the exports they were trained on), activate
one (admin), propose judged grasps from it (annotator; ``server.studio.proposals``). Listing and activating need no
torch; proposing does (503 ``torch_missing`` without it)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse

from annotation_db import queries
from annotation_db.engine import session_scope
from annotation_db.filestore import FileStore
from annotation_db.models import User
from server.api.deps import AdminUser, AnnotatorUser, Name, RowId, Studio
from server.api.replies import ModelInfo, ModelList, ModelSummary, ProposalJob, ProposalReply
from server.api.schemas import ProposalCreate
from server.learn import store as model_store
from server.studio import proposals as proposal_runs
from server.studio.proposal_jobs import session_progress
from server.studio.proposals import MAX_PROPOSALS, torch_available

router = APIRouter(tags=["models"])


@router.get("/api/models", response_model=ModelList, response_model_exclude_unset=True)
def list_models(studio: Studio, _: AnnotatorUser) -> dict:
    """Every stored model with its metrics and the data it was trained on; ``active``: the active one's name;
    ``torch``: whether this server can sample from them (the pages hide Propose otherwise). A page that asks is
    about to show Propose: the lift worker loads the active model now (torch's import takes seconds)."""
    active = model_store.active_model()
    items = [model_store.model_summary(name, active) for name in model_store.list_models()]
    torch = torch_available()
    lifts = studio.lifts
    sha = next((m.get("weights_sha256") for m in items if m.get("name") == active), None)
    if torch and lifts is not None and active and sha:
        lifts.warm_model(active, sha)
    return {"active": active, "torch": torch, "items": items}


@router.get("/api/models/{name}", response_model=ModelInfo, response_model_exclude_unset=True)
def get_model(name: Name, _: AnnotatorUser) -> dict:
    """One model's ``model.json`` (config, hands with joint names and limits, data manifests, metrics)."""

    return model_store.model_summary(name, model_store.active_model(), full=True)


@router.post("/api/models/{name}/activate", response_model=ModelSummary, response_model_exclude_unset=True)
def activate_model(name: Name, studio: Studio, actor: AdminUser) -> dict:
    """Make it the model proposals sample from (its weights checked first)."""
    record = model_store.activate_model(name, by=actor.name)
    with session_scope(studio.engine) as s:
        queries.audit(s, s.get(User, actor.id), "model.activate", "model", name, record)
    return model_store.model_summary(name, model_store.active_model())


@router.post(
    "/api/proposals",
    status_code=201,
    response_model=ProposalReply,
    response_model_exclude_unset=True,
    responses={202: {"model": ProposalJob, "description": "background: the job to poll"}},
)
def propose(
    body: ProposalCreate, studio: Studio, user: AnnotatorUser
) -> dict | JSONResponse:
    """Sample ``n`` grasps, judge each in MuJoCo, store them ranked as pending grasps (``source`` ``model``).
    ``background``: checked at once, then run in the background: 202 with a job to poll for its progress.
    ``session``: your live session whose stream gets the run's progress messages."""

    settings = studio.settings

    def run(progress=None, on_item=None) -> dict:
        return proposal_runs.propose(
            studio.engine,
            body.hand,
            body.object,
            body.n,
            model=body.model,
            seed=seed,
            annotator_id=user.id,
            lift_params=settings.lift_params(),
            file_store=FileStore(settings.file_store),
            progress=progress,
            lifts=studio.lifts,
            on_item=on_item,
            checked=(info, seed),
        )

    info, seed = proposal_runs.check_request(body.hand, body.object, body.n, body.model, body.seed)  # errors before any work
    proposal_runs.check_new(studio.engine, info, body.hand, body.object, seed, body.n)
    stream = session_progress(studio.sessions, body.session, user, body.n)
    if body.background:
        return JSONResponse(studio.proposal_jobs.start(user.id, body.n, run, stream), status_code=202)
    return studio.proposal_jobs.run_now(run, stream)


@router.get("/api/proposals/jobs/{job_id}", response_model=ProposalJob, response_model_exclude_unset=True)
def proposal_job(
    job_id: RowId, studio: Studio, user: AnnotatorUser,
    since: Annotated[int, Query(ge=0, le=MAX_PROPOSALS, description="skip the first judged items (seen already)")] = 0,
) -> dict:  # fmt: skip
    """A background proposal run: ``{id, status, judged, n, items, since, reply, error}`` (yours; admins: any):
    ``items`` the proposals judged so far (from the ``since``-th), each as soon as it is judged."""
    return studio.proposal_jobs.get(job_id, user, since)
