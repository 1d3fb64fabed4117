//! Model downloads: the latest reward model and policy as safetensors, and JSON descriptions of their inputs, normalisation and tensors.

use super::api::parse_id;
use super::openapi::ErrorBody;
use super::{Admin, AppError, AppState, EXTERNAL_ENV};
use crate::config::ExperimentConfig;
use crate::domain::ExperimentId;
use crate::sim::ActionSpace;
use crate::store::{ExperimentRow, ModelKind, ModelRow};
use axum::extract::{Path, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use serde_json::Value;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(reward_model))
        .routes(routes!(reward_model_json))
        .routes(routes!(policy))
        .routes(routes!(policy_json))
}

/// Which of an experiment's models a route serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Which {
    Reward,
    Policy,
}

impl Which {
    fn kind(self) -> ModelKind {
        match self {
            Which::Reward => ModelKind::Reward,
            // The worker's checkpoint is the policy's weights (actor, critic, normalisation).
            Which::Policy => ModelKind::Checkpoint,
        }
    }

    fn slug(self) -> &'static str {
        match self {
            Which::Reward => "reward-model",
            Which::Policy => "policy",
        }
    }
}

async fn latest(
    state: &AppState,
    raw_id: &str,
    which: Which,
) -> Result<(ExperimentRow, ModelRow), AppError> {
    let id = ExperimentId(parse_id(raw_id, "experiment")?);
    let experiment = state.experiment_or_404(id).await?;
    let model = state
        .store
        .latest_model(id, which.kind())
        .await?
        .ok_or_else(|| {
            AppError::NotFound(match which {
                Which::Reward => format!(
                    "experiment {id} has no reward model yet: one is fitted once enough labels arrive"
                ),
                Which::Policy => format!(
                    "experiment {id} has no policy yet: its worker saves one after its first training iterations"
                ),
            })
        })?;
    Ok((experiment, model))
}

fn attachment(experiment: &ExperimentRow, model: ModelRow, which: Which) -> Response {
    let file = format!(
        "clicker-{}-{}-v{}.safetensors",
        experiment.id,
        which.slug(),
        model.version
    );
    (
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{file}\""),
            ),
        ],
        model.weights,
    )
        .into_response()
}

/// A safetensors file: bytes, not JSON (its layout: the `.json` route beside it).
#[derive(ToSchema)]
#[schema(value_type = String, format = Binary)]
#[allow(dead_code)]
struct Safetensors(Vec<u8>);

/// The latest reward model (the r̂ ensemble) as safetensors.
#[utoipa::path(get, path = "/api/v1/experiments/{id}/reward-model", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "safetensors bytes", content_type = "application/octet-stream", body = Safetensors,
            headers(("Content-Disposition" = String, description = "attachment; filename=\"clicker-ID-reward-vN.safetensors\""))),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment, or no reward model yet", body = ErrorBody),
    ))]
async fn reward_model(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Response, AppError> {
    let (experiment, model) = latest(&state, &raw_id, Which::Reward).await?;
    Ok(attachment(&experiment, model, Which::Reward))
}

/// The latest policy (actor, critic and observation/return normalisation) as safetensors.
#[utoipa::path(get, path = "/api/v1/experiments/{id}/policy", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "safetensors bytes", content_type = "application/octet-stream", body = Safetensors,
            headers(("Content-Disposition" = String, description = "attachment; filename=\"clicker-ID-policy-vN.safetensors\""))),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment, or no policy yet", body = ErrorBody),
    ))]
async fn policy(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Response, AppError> {
    let (experiment, model) = latest(&state, &raw_id, Which::Policy).await?;
    Ok(attachment(&experiment, model, Which::Policy))
}

/// One tensor of a safetensors file, from its header.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, ToSchema)]
pub struct TensorInfo {
    pub name: String,
    /// e.g. "F32".
    pub dtype: String,
    pub shape: Vec<usize>,
}

/// The tensors named in a safetensors header, sorted by name (the data is not read).
pub fn tensor_infos(bytes: &[u8]) -> Result<Vec<TensorInfo>, String> {
    let (_, metadata) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| format!("not a safetensors file: {e}"))?;
    let mut infos: Vec<TensorInfo> = metadata
        .tensors()
        .into_iter()
        .map(|(name, info)| TensorInfo {
            name,
            dtype: format!("{:?}", info.dtype),
            shape: info.shape.clone(),
        })
        .collect();
    infos.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(infos)
}

/// Members of a reward ensemble: its tensors are prefixed `member0.`, `member1.`, ….
pub fn ensemble_size(tensors: &[TensorInfo]) -> usize {
    let mut members: Vec<&str> = tensors
        .iter()
        .filter_map(|t| t.name.split_once('.').map(|(prefix, _)| prefix))
        .filter(|p| {
            p.strip_prefix("member")
                .is_some_and(|n| n.parse::<u32>().is_ok())
        })
        .collect();
    members.sort_unstable();
    members.dedup();
    members.len()
}

#[derive(Debug, Serialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum ActionSpaceJson {
    /// `n` actions numbered 0..n; r̂ sees them one-hot.
    Discrete { n: usize },
    /// A box of `dim` reals, clipped to [low, high] as the environment applies them.
    Continuous {
        dim: usize,
        low: Vec<f32>,
        high: Vec<f32>,
    },
}

impl From<&ActionSpace> for ActionSpaceJson {
    fn from(space: &ActionSpace) -> Self {
        match space {
            ActionSpace::Discrete(n) => ActionSpaceJson::Discrete { n: *n },
            ActionSpace::Continuous { low, high } => ActionSpaceJson::Continuous {
                dim: low.len(),
                low: low.clone(),
                high: high.clone(),
            },
        }
    }
}

/// Which model a description is of (the document's names for `ModelDescription.model`).
#[derive(Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
#[allow(dead_code)]
enum ModelName {
    RewardModel,
    Policy,
}

/// What a model's network reads (the document's names for `ModelDescription.inputs`).
#[derive(Serialize, ToSchema)]
#[allow(dead_code)]
enum ModelInputs {
    #[serde(rename = "observation")]
    Observation,
    #[serde(rename = "observation+action")]
    ObservationAndAction,
}

/// What a client needs to run a downloaded model without reading Clicker's source.
#[derive(Debug, Serialize, ToSchema)]
struct ModelDescription {
    #[schema(value_type = i64)]
    experiment_id: ExperimentId,
    #[schema(value_type = ModelName)]
    model: &'static str,
    version: i64,
    created_at_ms: i64,
    env: String,
    /// Length of one observation vector (null for external environments).
    observation_dim: Option<usize>,
    action_space: Option<ActionSpaceJson>,
    /// What the network reads: "observation", or "observation+action" (r̂(o, a)). A reward
    /// model that ignores actions still takes a row of observation ++ encoded action, with
    /// the action part zero.
    #[schema(value_type = ModelInputs)]
    inputs: &'static str,
    /// Columns of one input row.
    input_dim: Option<usize>,
    /// Ensemble members (reward model only): r̂ is their mean.
    ensemble_size: Option<usize>,
    /// The normalisation tensors in the file (e.g. input_mean/input_std, obs_norm.mean/var/count).
    normalisation: Vec<String>,
    /// Notes on how to apply the weights.
    #[schema(value_type = Object)]
    details: Value,
    /// The worker's figures for this version (losses, accuracy, env steps, …).
    #[schema(value_type = Object)]
    metrics: Value,
    tensors: Vec<TensorInfo>,
    /// Where the safetensors bytes are.
    download_url: String,
}

fn describe(
    experiment: &ExperimentRow,
    model: &ModelRow,
    which: Which,
) -> Result<ModelDescription, AppError> {
    let tensors = tensor_infos(&model.weights)
        .map_err(|e| AppError::Internal(anyhow::anyhow!("stored {}: {e}", which.slug())))?;
    let env = if experiment.env_id == EXTERNAL_ENV {
        None
    } else {
        crate::sim::make(&experiment.env_id)
    };
    let config: ExperimentConfig = serde_json::from_str(&experiment.config_json)
        .map_err(|e| AppError::Internal(anyhow::anyhow!("experiment config: {e}")))?;
    let learner = crate::worker::learner_config(&experiment.env_id, &config)
        .map_err(|e| AppError::Internal(anyhow::anyhow!("experiment config: {e}")))?;
    let space = env.as_ref().map(|e| e.action_space());
    let observation_dim = env.as_ref().map(|e| e.observation_dim());
    let normalisation: Vec<String> = tensors
        .iter()
        .map(|t| t.name.as_str())
        .filter(|n| match which {
            Which::Reward => matches!(*n, "input_mean" | "input_std" | "norm_mean" | "norm_std"),
            Which::Policy => n.starts_with("obs_norm.") || n.starts_with("return_norm."),
        })
        .map(str::to_string)
        .collect();
    let (inputs, input_dim, ensemble, details) = match which {
        Which::Reward => {
            let input_dim = tensors
                .iter()
                .find(|t| t.name == "input_mean")
                .and_then(|t| t.shape.first().copied());
            let inputs = if learner.reward.use_actions {
                "observation+action"
            } else {
                "observation"
            };
            let details = serde_json::json!({
                "row": "observation ++ encoded action (one-hot for discrete actions, the clipped vector for continuous ones); zeros for the action when inputs is \"observation\"",
                "input_normalisation": "x = clamp((row - input_mean) / input_std, -input_clip, input_clip)",
                "input_clip": learner.reward.input_clip,
                "output": "member i: (net_i(x) - norm_mean[i]) / norm_std[i]; r̂ is the mean over members",
                "output_tanh": learner.reward.output_tanh,
                "hidden": learner.reward.hidden,
            });
            (inputs, input_dim, Some(ensemble_size(&tensors)), details)
        }
        Which::Policy => {
            let details = serde_json::json!({
                "observation_normalisation": "when norm_obs: clamp((o - obs_norm.mean) / sqrt(obs_norm.var + 1e-8), -10, 10)",
                "norm_obs": learner.ppo.norm_obs,
                "norm_reward": learner.ppo.norm_reward,
            });
            ("observation", observation_dim, None, details)
        }
    };
    Ok(ModelDescription {
        experiment_id: experiment.id,
        model: match which {
            Which::Reward => "reward_model",
            Which::Policy => "policy",
        },
        version: model.version,
        created_at_ms: model.created_at,
        env: experiment.env_id.clone(),
        observation_dim,
        action_space: space.as_ref().map(ActionSpaceJson::from),
        inputs,
        input_dim,
        ensemble_size: ensemble,
        normalisation,
        details,
        metrics: serde_json::from_str(&model.metrics_json).unwrap_or(Value::Null),
        tensors,
        download_url: format!("/api/v1/experiments/{}/{}", experiment.id, which.slug()),
    })
}

/// What the latest reward model takes and holds: inputs, normalisation, ensemble size, tensors.
#[utoipa::path(get, path = "/api/v1/experiments/{id}/reward-model.json", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "The description", body = ModelDescription),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment, or no reward model yet", body = ErrorBody),
    ))]
async fn reward_model_json(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<ModelDescription>, AppError> {
    let (experiment, model) = latest(&state, &raw_id, Which::Reward).await?;
    Ok(Json(describe(&experiment, &model, Which::Reward)?))
}

/// What the latest policy takes and holds: observation size, action space, normalisation, tensors.
#[utoipa::path(get, path = "/api/v1/experiments/{id}/policy.json", tag = "admin",
    params(("id" = i64, Path, description = "Experiment id")),
    responses(
        (status = 200, description = "The description", body = ModelDescription),
        (status = 401, description = "No or an unknown token", body = ErrorBody),
        (status = 403, description = "Not the admin", body = ErrorBody),
        (status = 404, description = "No such experiment, or no policy yet", body = ErrorBody),
    ))]
async fn policy_json(
    State(state): State<AppState>,
    _admin: Admin,
    Path(raw_id): Path<String>,
) -> Result<Json<ModelDescription>, AppError> {
    let (experiment, model) = latest(&state, &raw_id, Which::Policy).await?;
    Ok(Json(describe(&experiment, &model, Which::Policy)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f32_tensor(name: &str, shape: Vec<usize>) -> (String, Vec<u8>, Vec<usize>) {
        let n: usize = shape.iter().product();
        (name.to_string(), vec![0u8; 4 * n], shape)
    }

    #[test]
    fn a_safetensors_header_names_tensors_shapes_and_members() {
        let raw = [
            f32_tensor("member0.l0.weight", vec![4, 3]),
            f32_tensor("member1.l0.weight", vec![4, 3]),
            f32_tensor("input_mean", vec![3]),
            f32_tensor("l2", vec![1]),
        ];
        let views: Vec<(String, safetensors::tensor::TensorView)> = raw
            .iter()
            .map(|(name, bytes, shape)| {
                let view = safetensors::tensor::TensorView::new(
                    safetensors::Dtype::F32,
                    shape.clone(),
                    bytes,
                )
                .expect("view");
                (name.clone(), view)
            })
            .collect();
        let bytes = safetensors::tensor::serialize(views, None).expect("serialise");
        let infos = tensor_infos(&bytes).expect("header");
        assert_eq!(infos.len(), 4);
        assert_eq!(infos[0].name, "input_mean");
        assert_eq!(infos[0].shape, vec![3]);
        assert_eq!(infos[0].dtype, "F32");
        assert_eq!(ensemble_size(&infos), 2);
        assert!(tensor_infos(b"not safetensors").is_err());
    }
}
