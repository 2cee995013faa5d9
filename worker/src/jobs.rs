//! What a worker does with each kind of job: pure `abs-core` calls on the calling (blocking)
//! thread, turned into result messages. Each checks its cancellation flag at least once per
//! DQN episode, Monte-Carlo rollout, evaluation case and cloning epoch.

use std::time::Instant;

use abs_core::cancel::Cancel;
use abs_core::demonstration::{self, DemonstrationSet, Format, ReadOptions};
use abs_core::evaluation::{self, CaseResult};
use abs_core::experiment::{self, ResolvedConfig};
use abs_core::learner::Dqn;
use abs_core::policy::{Actor, Policy};
use abs_core::sim::WorldConfig;
use abs_proto::convert::{self, IterationResult};
use abs_proto::v1;
use anyhow::{Context, Result, anyhow};

/// What a job came to: the result to report, and for a training job the whole learner state
/// it ended with (the worker holds it for the next iteration; the result may carry only what
/// changed).
pub struct Outcome {
    /// The result message.
    pub result: v1::complete_request::Result,
    /// A training job's learner state, whole.
    pub learner_state: Option<Vec<u8>>,
}

/// Run one job's payload to its result; `warm` is the learner state a training job starts
/// from, when it has one (sent with the job, or held by the worker).
pub fn run(payload: v1::job::Payload, warm: Option<&[u8]>, cancel: &Cancel) -> Result<Outcome> {
    use v1::complete_request::Result as R;
    Ok(match payload {
        v1::job::Payload::TrainIteration(message) => {
            let (result, state) = train(&message, warm, cancel)?;
            Outcome { result: R::TrainIteration(result), learner_state: Some(state) }
        }
        v1::job::Payload::Evaluate(message) => {
            Outcome { result: R::Evaluate(evaluate(&message, cancel)?), learner_state: None }
        }
        v1::job::Payload::CloneBehaviour(message) => {
            Outcome { result: R::CloneBehaviour(clone(&message, cancel)?), learner_state: None }
        }
    })
}

/// One apprenticeship iteration: its result, which carries the learner state as a delta onto
/// the warm start when that pays ([`abs_core::learner::dqn::delta_pays`]), and the whole
/// learner state it ended with.
pub fn train(
    message: &v1::TrainIteration,
    warm: Option<&[u8]>,
    cancel: &Cancel,
) -> Result<(v1::TrainIterationResult, Vec<u8>)> {
    let started = Instant::now();
    let job = convert::iteration_job(message).map_err(|e| anyhow!("train_iteration: {e}"))?;
    // Checked again here, before anything is allocated: a job is only as sound as its sender.
    abs_core::bounds::check(&job.config)?;
    let learner = job.config.learner()?;
    let warm = match warm {
        Some(bytes) if !bytes.is_empty() => Some(Dqn::from_bytes(job.config.dqn.clone(), bytes)?),
        _ => None,
    };
    let warmed = warm.is_some() && !message.warm_start_attempt.is_empty();
    let output = experiment::run_iteration(&job, warm, learner, cancel)?;
    let compute = experiment::Compute::of(learner);
    let policy = Policy {
        task: job.task,
        network: output.dqn.network(),
        members: Vec::new(),
        normalisation: abs_core::environment::Normalisation::for_task(job.task, &job.config.world),
        provenance: serde_json::json!({
            "task": job.task.name(), "seed": job.seed, "iteration": job.index,
            "candidate": job.candidate, "backend": compute.backend, "kernel": compute.kernel,
        }),
    };
    let whole = output.dqn.to_bytes();
    // What the iteration changed travels instead of the whole state when that pays (at most
    // half its size): the coordinator composes it onto the state this worker started from.
    let delta = match warmed {
        true => output
            .dqn
            .to_delta()
            .filter(|d| abs_core::learner::dqn::delta_pays(d.len(), whole.len())),
        false => None,
    };
    let (learner_state, learner_state_base) = match delta {
        Some(delta) => (delta, message.warm_start_attempt.clone()),
        None => (whole.clone(), String::new()),
    };
    let result = convert::train_iteration_result(IterationResult {
        mu: output.mu,
        mu_by_kind: output.mu_by_kind,
        curve: output.curve,
        epsilon: output.epsilon,
        policy: policy.to_safetensors()?,
        learner_state,
        learner_state_base,
        seconds: started.elapsed().as_secs_f64(),
        compute,
    });
    Ok((result, whole))
}

/// Fly test cases with a policy, or with the demonstrator when none is given.
pub fn evaluate(message: &v1::Evaluate, cancel: &Cancel) -> Result<v1::EvaluateResult> {
    let started = Instant::now();
    let task = convert::task_named(&message.task).map_err(|e| anyhow!("evaluate: {e}"))?;
    let world: WorldConfig =
        serde_json::from_str(&message.world_json).context("evaluate: world_json")?;
    abs_core::bounds::check_world(&world)?;
    let mut actor = if message.policy.is_empty() {
        None
    } else {
        Some(Actor::new(Policy::from_safetensors(&message.policy)?))
    };
    let mut results: Vec<CaseResult> = Vec::new();
    for case in &message.cases {
        cancel.check()?;
        let case = convert::case(case).map_err(|e| anyhow!("evaluate: {e}"))?;
        let result = match actor.as_mut() {
            Some(actor) => evaluation::run_case(task, world, &case, &mut |r| actor.act(r))?,
            None => {
                let mut pilot = evaluation::demonstrator_agent(task, &world, &case);
                evaluation::run_case(task, world, &case, &mut pilot)?
            }
        };
        results.push(result);
    }
    Ok(v1::EvaluateResult {
        cases: results.iter().map(convert::case_result).collect(),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Behavioural cloning.
pub fn clone(message: &v1::CloneBehaviour, cancel: &Cancel) -> Result<v1::CloneBehaviourResult> {
    let started = Instant::now();
    let task = convert::task_named(&message.task).map_err(|e| anyhow!("clone_behaviour: {e}"))?;
    let config: ResolvedConfig =
        serde_json::from_str(&message.config_json).context("clone_behaviour: config_json")?;
    abs_core::bounds::check(&config)?;
    let sets: Vec<DemonstrationSet> = message
        .demonstrations
        .iter()
        .map(|bytes| demonstration::read(Format::Json, bytes, &ReadOptions::default()))
        .collect::<Result<_, _>>()?;
    let references: Vec<&DemonstrationSet> = sets.iter().collect();
    let kept = experiment::budgeted(&references, &config, message.seed)?;
    let references: Vec<&DemonstrationSet> = kept.iter().map(|set| set.as_ref()).collect();
    let policy = experiment::behavioural_cloning(task, &references, &config, message.seed, cancel)?;
    let accuracy = references.iter().map(|set| experiment::accuracy(&policy, set)).sum::<f64>()
        / references.len().max(1) as f64;
    Ok(v1::CloneBehaviourResult {
        policy: policy.to_safetensors()?,
        accuracy,
        seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A worker checks a job's settings before it allocates anything, whoever sent the job.
    #[test]
    fn a_job_with_settings_out_of_range_is_refused_before_anything_is_allocated() {
        use abs_core::Task;
        use abs_core::experiment::{ExperimentConfig, IterationJob};
        let mut config = ExperimentConfig::default().resolve(Task::Climb);
        config.dqn.replay_capacity = usize::MAX / 2;
        let job = IterationJob {
            task: Task::Climb,
            config,
            seed: 1,
            index: 0,
            candidate: 0,
            weights: Vec::new(),
            epsilon: 1.0,
            margin: 0.0,
        };
        let message = convert::train_iteration(&job, Vec::new(), String::new());
        let error = train(&message, None, &Cancel::never()).unwrap_err();
        assert!(error.to_string().contains("config.dqn.replay_capacity"), "{error:#}");
    }
}
