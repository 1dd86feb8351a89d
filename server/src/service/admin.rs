//! tonic handlers for `gordon.v1.AdminService` (its bearer-token check is a layer:
//! [`super::auth`]).
use std::sync::Arc;

use tonic::{Request, Response, Status};

use super::error::ServiceError;
use super::registry::{LoadedModel, SwapOp};
use super::scoring::Scorer;
use crate::proto::{self, admin_service_server::AdminService};

pub struct AdminApi {
    scorer: Arc<Scorer>,
}

impl AdminApi {
    pub fn new(scorer: Arc<Scorer>) -> Self {
        Self { scorer }
    }

    /// `counts`: live episodes per model, from [`Scorer::episodes_by_model`] (taken once
    /// per call: it walks every episode).
    fn status(
        &self,
        m: &Arc<LoadedModel>,
        counts: &[(Arc<LoadedModel>, usize)],
    ) -> proto::ModelStatus {
        let episodes = episodes_on(counts, m);
        let active = self
            .scorer
            .registry()
            .active(&m.task)
            .is_some_and(|a| Arc::ptr_eq(&a, m));
        proto::ModelStatus {
            task: m.task.clone(),
            version: m.version.clone(),
            model_hash: m.hash.clone(),
            active,
            episodes,
            path: m.path.clone(),
            subtasks: m.manifest.subtasks.len() as u32,
        }
    }

    fn changed(&self, m: &LoadedModel, op: SwapOp) {
        tracing::info!(task = %m.task, version = %m.version, hash = %m.hash, op = op.as_str(), "model change");
        self.scorer.metrics().swap(&m.task, op.as_str());
    }
}

fn episodes_on(counts: &[(Arc<LoadedModel>, usize)], m: &Arc<LoadedModel>) -> u32 {
    counts
        .iter()
        .find(|(x, _)| Arc::ptr_eq(x, m))
        .map_or(0, |(_, n)| *n as u32)
}

fn not_ready(scorer: &Scorer) -> Result<(), Status> {
    if scorer.registry().is_ready() {
        Ok(())
    } else {
        Err(ServiceError::Unavailable("models are still loading".into()).into())
    }
}

#[tonic::async_trait]
impl AdminService for AdminApi {
    async fn load_model(
        &self,
        request: Request<proto::LoadModelRequest>,
    ) -> Result<Response<proto::LoadModelResponse>, Status> {
        not_ready(&self.scorer)?;
        let req = request.into_inner();
        let registry = self.scorer.registry().clone();
        // Verification and the smoke pass are CPU work: off the reactor.
        let m = tokio::task::spawn_blocking(move || registry.load(&req.path, req.activate))
            .await
            .map_err(|e| Status::internal(e.to_string()))?
            .map_err(|e| Status::from(ServiceError::from(e)))?;
        self.changed(&m, SwapOp::Load);
        Ok(Response::new(proto::LoadModelResponse {
            model: Some(self.status(&m, &self.scorer.episodes_by_model())),
        }))
    }

    async fn activate_version(
        &self,
        request: Request<proto::ActivateVersionRequest>,
    ) -> Result<Response<proto::ModelStatus>, Status> {
        not_ready(&self.scorer)?;
        let req = request.into_inner();
        let m = self
            .scorer
            .registry()
            .activate(&req.task, &req.version)
            .map_err(ServiceError::from)?;
        self.changed(&m, SwapOp::Activate);
        Ok(Response::new(
            self.status(&m, &self.scorer.episodes_by_model()),
        ))
    }

    async fn rollback(
        &self,
        request: Request<proto::RollbackRequest>,
    ) -> Result<Response<proto::ModelStatus>, Status> {
        not_ready(&self.scorer)?;
        let m = self
            .scorer
            .registry()
            .rollback(&request.into_inner().task)
            .map_err(ServiceError::from)?;
        self.changed(&m, SwapOp::Rollback);
        Ok(Response::new(
            self.status(&m, &self.scorer.episodes_by_model()),
        ))
    }

    async fn unload_model(
        &self,
        request: Request<proto::UnloadModelRequest>,
    ) -> Result<Response<proto::UnloadModelResponse>, Status> {
        not_ready(&self.scorer)?;
        let req = request.into_inner();
        let m = self
            .scorer
            .registry()
            .unload(&req.task, &req.version)
            .map_err(ServiceError::from)?;
        self.changed(&m, SwapOp::Unload);
        Ok(Response::new(proto::UnloadModelResponse {
            episodes: episodes_on(&self.scorer.episodes_by_model(), &m),
        }))
    }

    async fn list_models(
        &self,
        request: Request<proto::ListModelsRequest>,
    ) -> Result<Response<proto::ListModelsResponse>, Status> {
        not_ready(&self.scorer)?;
        let task = request.into_inner().task;
        let snap = self.scorer.registry().snapshot();
        let counts = self.scorer.episodes_by_model();
        let models = snap
            .tasks
            .iter()
            .filter(|(t, _)| task.is_empty() || **t == task)
            .flat_map(|(_, t)| t.versions.values())
            .map(|m| self.status(m, &counts))
            .collect();
        Ok(Response::new(proto::ListModelsResponse { models }))
    }
}
