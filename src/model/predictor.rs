//! The joint visual-trajectory predictor, equations (3)-(7) of the paper.
//!
//! X_t = phi_mid(Z_t^mid) + phi_final(Z_t^final) + phi_traj(p_t)   (3), broadcast over the grid
//! -> temporal-spatial encoder -> context C at the latest step -> C + future-step embeddings
//! -> visual head: Z_hat_{K+j} = Z_K + dZ_{K+j}                       (4)
//! -> trajectory head on the pooled context, p_K and v_K:
//!    p_hat_{K+j} = p_K + j (p_K - p_{K-1}) + r_{K+j}                (5)-(7)

use candle_core::{Result, Tensor, D};
use candle_nn::{Module, VarBuilder};

use std::sync::Arc;

use super::config::{
    EncoderConfig, PointFeatures, PredictorConfig, RolloutConfig, RolloutMode, TrajBase, TrajPool, TrajPrior,
    VisualAction, VisualBase,
};
use super::kernels;
use super::kernels::autograd::broadcast_add;
use super::layers::{autograd_kernels, embedding_param, softmax_last_dim, tracked, Block, LayerNorm, Linear, Mlp};
use super::neighbours::NeighbourBaseline;
use super::state::LatentState;

/// One temporal-spatial layer: attention across the history steps at each grid location, then
/// attention across the grid within each step (divided space-time attention).
#[derive(Debug, Clone)]
struct TemporalSpatialBlock {
    temporal: Block,
    spatial: Block,
}

impl TemporalSpatialBlock {
    fn new(cfg: &PredictorConfig, vb: VarBuilder) -> Result<Self> {
        let block = |vb| {
            Block::new(
                cfg.hidden_size,
                cfg.num_heads,
                cfg.mlp_hidden_size,
                true,
                cfg.layer_norm_eps,
                vb,
            )
        };
        Ok(Self {
            temporal: block(vb.pp("temporal"))?,
            spatial: block(vb.pp("spatial"))?,
        })
    }

    /// x: [batch, steps, tokens, hidden]
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, k, n, d) = x.dims4()?;
        if tracked(&[x]) && autograd_kernels(&[x]) {
            // Training: each regrouping is one graph node (`swap_middle_axes`), not two.
            let t = kernels::autograd::swap_middle_axes(x, [b, k, n, d], (b * n, k, d))?;
            let t = self.temporal.forward(&t, None)?;
            let s = kernels::autograd::swap_middle_axes(&t, [b, n, k, d], (b * k, n, d))?;
            return self.spatial.forward(&s, None)?.reshape((b, k, n, d));
        }
        let t = x.transpose(1, 2)?.reshape((b * n, k, d))?;
        let t = self
            .temporal
            .forward(&t, None)?
            .reshape((b, n, k, d))?
            .transpose(1, 2)?;
        let s = t.reshape((b * k, n, d))?;
        self.spatial.forward(&s, None)?.reshape((b, k, n, d))
    }
}

/// Attention pooling over the grid for the trajectory head (`TrajPool::Attention`). Per future step and
/// head, a query made from the step's mean token scores every token of that step against a key, and the
/// tokens themselves (no value projection) are averaged with the softmax weights. The query layer starts
/// at zero: every score is then 0, the weights uniform, and the pool exactly the paper's mean, so a
/// mean-pooled predictor can be fine-tuned into this one from where it stands.
#[derive(Debug, Clone)]
struct AttentionPool {
    query: Linear,
    key: Linear,
    num_heads: usize,
}

impl AttentionPool {
    fn new(dim: usize, num_heads: usize, vb: VarBuilder) -> Result<Self> {
        if num_heads == 0 || !dim.is_multiple_of(num_heads) {
            candle_core::bail!("attention pool: hidden size {dim} is not a multiple of {num_heads} heads");
        }
        let query = vb
            .pp("query")
            .get_with_hints((dim, dim), "weight", candle_nn::Init::Const(0.0))?;
        Ok(Self {
            query: Linear::from_tensors(query, None)?,
            key: Linear::new(dim, dim, true, vb.pp("key"))?,
            num_heads,
        })
    }

    /// tokens: [b, s, n, d] -> [b, s, d].
    fn forward(&self, tokens: &Tensor) -> Result<Tensor> {
        let (b, s, n, d) = tokens.dims4()?;
        let (h, dh) = (self.num_heads, d / self.num_heads);
        let heads = |t: &Tensor| -> Result<Tensor> { t.reshape((b * s, n, h, dh))?.transpose(1, 2)?.contiguous() };
        let q = self.query.forward(&tokens.mean(2)?)?.reshape((b * s, h, 1, dh))?;
        let k = heads(&self.key.forward(tokens)?)?; // [bs, h, n, dh]
        let v = heads(tokens)?;
        let scores = (q.matmul(&k.t()?)? * (1.0 / (dh as f64).sqrt()))?; // [bs, h, 1, n]
        softmax_last_dim(&scores)?.matmul(&v)?.reshape((b, s, d))
    }
}

#[derive(Debug, Clone)]
pub struct Predictor {
    phi_mid: Linear,
    phi_final: Linear,
    phi_traj: Mlp,
    /// [history, hidden]: which history step a token belongs to.
    time_embed: Tensor,
    /// `depth_embedding`: [chunks of a rollout, hidden], which chunk of the rollout a forward is.
    depth_embed: Option<Tensor>,
    /// `observed_context`: the layer from the first forward's context to a later forward's step
    /// representations (chunked predictors only).
    observed_layer: Option<Linear>,
    /// [tokens, hidden]: where on the grid a token sits.
    space_embed: Tensor,
    blocks: Vec<TemporalSpatialBlock>,
    /// [steps per forward, hidden]: the learned future-step embeddings.
    future_embed: Tensor,
    visual_blocks: Vec<Block>,
    visual_norm: LayerNorm,
    visual_out: Linear,
    /// `visual_head_action = "tip"`: the layer from each token's tip features to the hidden width,
    /// and the token centres [tokens, 2] (x, y in [0, 1]) the features are measured from.
    visual_action: Option<(Linear, Tensor)>,
    /// `None`: the mean over the grid.
    traj_pool: Option<AttentionPool>,
    traj_norm: LayerNorm,
    traj_mlp: Mlp,
    mode: RolloutMode,
    history: usize,
    velocity_scale: f64,
    head_features: PointFeatures,
    prior_kind: TrajPrior,
    /// The bank of the `neighbour` prior (`with_prior`).
    prior: Option<Arc<NeighbourBaseline>>,
    visual_base: VisualBase,
    traj_base: TrajBase,
    /// Steps a rollout predicts (`rollout.horizon`): the length of the `observed` trajectory base.
    horizon: usize,
}

/// What a rollout fixes from its observed history before its first forward.
#[derive(Debug, Clone, Default)]
pub(crate) struct RolloutPlan {
    /// The `neighbour` trajectory prior: per future step, its displacement from p_K, [b, steps of
    /// the bank, 2]; `None` for constant velocity, which each forward computes from its own window.
    prior: Option<Tensor>,
    /// `visual_residual_base = "observed"`: the last observed latent grids, [b, 1, n, 2 de].
    anchor: Option<Tensor>,
    /// `traj_residual_base = "observed"`: every future step's trajectory base from the observed
    /// history, absolute, [b, horizon, 2].
    points_base: Option<Tensor>,
    /// `observed_context`: the rollout's first forward's context [b, 1, n, hidden], which that
    /// forward leaves here for the later ones.
    observed_context: std::cell::OnceCell<Tensor>,
}

impl Predictor {
    pub(crate) fn new(
        cfg: &PredictorConfig,
        enc: &EncoderConfig,
        rollout: &RolloutConfig,
        mode: RolloutMode,
        vb: VarBuilder,
    ) -> Result<Self> {
        let d = cfg.hidden_size;
        let de = enc.hidden_size;
        let n = enc.tokens_per_grid();
        let steps = mode.steps_per_forward(rollout);
        let block = |vb| Block::new(d, cfg.num_heads, cfg.mlp_hidden_size, true, cfg.layer_norm_eps, vb);
        let vh = vb.pp("visual_head");
        let th = vb.pp("traj_head");
        Ok(Self {
            phi_mid: Linear::new(de, d, true, vb.pp("phi_mid"))?,
            phi_final: Linear::new(de, d, true, vb.pp("phi_final"))?,
            phi_traj: Mlp::new(4, cfg.traj_embed_hidden, d, vb.pp("phi_traj"))?,
            time_embed: embedding_param(&[rollout.history, d], "time_embed", &vb)?,
            depth_embed: match cfg.depth_embedding {
                false => None,
                true => Some(embedding_param(
                    &[rollout.horizon.div_ceil(steps), d],
                    DEPTH_EMBED,
                    &vb,
                )?),
            },
            observed_layer: match (cfg.observed_context, mode) {
                // Zero at the start, so a bundle trained without it forecasts the same points.
                (true, RolloutMode::Chunked) => Some(Linear::with_std(d, d, false, 0.0, vb.pp(OBSERVED_CONTEXT))?),
                _ => None,
            },
            space_embed: embedding_param(&[n, d], "space_embed", &vb)?,
            blocks: (0..cfg.num_layers)
                .map(|i| TemporalSpatialBlock::new(cfg, vb.pp("blocks").pp(i)))
                .collect::<Result<_>>()?,
            future_embed: embedding_param(&[steps, d], "future_embed", &vb)?,
            visual_blocks: (0..cfg.visual_head_layers)
                .map(|i| block(vh.pp("blocks").pp(i)))
                .collect::<Result<_>>()?,
            visual_norm: LayerNorm::new(d, cfg.layer_norm_eps, vh.pp("norm"))?,
            visual_out: Linear::with_std(d, 2 * de, true, cfg.head_init_std, vh.pp("out"))?,
            visual_action: match cfg.visual_head_action {
                VisualAction::None => None,
                // Zero at the start, so a bundle trained without it forecasts the same frames.
                VisualAction::Tip => Some((
                    Linear::with_std(TIP_FEATURES, d, true, 0.0, vh.pp("action"))?,
                    token_centres(enc.grid_side(), vb.device())?,
                )),
            },
            traj_pool: match cfg.traj_head_pool {
                TrajPool::Mean => None,
                TrajPool::Attention => Some(AttentionPool::new(d, cfg.num_heads, th.pp("pool"))?),
            },
            traj_norm: LayerNorm::new(d, cfg.layer_norm_eps, th.pp("norm"))?,
            traj_mlp: Mlp::with_out_std(
                d + cfg.traj_head_features.width(rollout.history),
                cfg.traj_head_hidden,
                2,
                cfg.head_init_std,
                th.pp("mlp"),
            )?,
            mode,
            history: rollout.history,
            velocity_scale: cfg.traj_velocity_scale,
            head_features: cfg.traj_head_features,
            prior_kind: cfg.traj_prior,
            prior: None,
            visual_base: cfg.visual_residual_base,
            traj_base: cfg.traj_residual_base,
            horizon: rollout.horizon,
        })
    }

    /// Attaches the bank of the `neighbour` trajectory prior. A `neighbour` predictor needs one, a
    /// `constant_velocity` one takes none.
    pub(crate) fn with_prior(mut self, bank: Option<Arc<NeighbourBaseline>>) -> Result<Self> {
        match (self.prior_kind, &bank) {
            (TrajPrior::Neighbour, None) => {
                candle_core::bail!("predictor.traj_prior = \"neighbour\" needs the bundle's trajectory prior bank")
            }
            (TrajPrior::ConstantVelocity, Some(_)) => {
                candle_core::bail!("a constant-velocity predictor takes no trajectory prior bank")
            }
            _ => {}
        }
        self.prior = bank;
        Ok(self)
    }

    /// The plan of a whole rollout from its observed history window: the trajectory prior (see
    /// `RolloutPlan`) and, with `visual_residual_base = "observed"`, the latent every chunk's visual
    /// residual is added to. With `leave_out_exact` (training on clips that are in the bank) a bank
    /// entry with the query's own history is not its neighbour.
    pub(crate) fn rollout_plan(&self, history: &LatentState, leave_out_exact: bool) -> Result<RolloutPlan> {
        let anchor = match self.visual_base {
            VisualBase::Latest => None,
            VisualBase::Observed => Some(history.narrow_steps(history.steps()? - 1, 1)?.grids()?),
        };
        let prior = self.rollout_prior(&history.points, leave_out_exact)?;
        let points_base = match self.traj_base {
            TrajBase::Chained => None,
            TrajBase::Observed => Some(self.points_from_prior(&history.points, prior.as_ref())?),
        };
        Ok(RolloutPlan {
            prior,
            anchor,
            points_base,
            observed_context: Default::default(),
        })
    }

    /// The trajectory prior's forecast of every rollout step from the observed window
    /// `history_points` [b, K, 2], as points [b, horizon, 2]: the neighbour forecast with the bank, else
    /// constant velocity from the window's last two points. A rollout whose trajectory residuals are
    /// all zero forecasts exactly these points, so it is the baseline that shows what the learned
    /// residual adds (the evaluation's `trajectory_prior` row).
    pub(crate) fn prior_points(&self, history_points: &Tensor) -> Result<Tensor> {
        let prior = self.rollout_prior(history_points, false)?;
        self.points_from_prior(history_points, prior.as_ref())
    }

    /// The window's last point plus the prior's displacements, or constant velocity without them.
    fn points_from_prior(&self, history_points: &Tensor, prior: Option<&Tensor>) -> Result<Tensor> {
        let k = history_points.dim(1)?;
        let p_last = history_points.narrow(1, k - 1, 1)?;
        match prior {
            Some(d) => p_last.broadcast_add(d),
            None => {
                let velocity = p_last.sub(&history_points.narrow(1, k - 2, 1)?)?;
                constant_velocity(&p_last, &velocity, self.horizon)
            }
        }
    }

    fn rollout_prior(&self, history_points: &Tensor, leave_out_exact: bool) -> Result<Option<Tensor>> {
        let Some(bank) = &self.prior else {
            return Ok(None);
        };
        let (b, k, _) = history_points.dims3()?;
        let pts = history_points.to_dtype(candle_core::DType::F32)?.to_vec3::<f32>()?;
        let steps = bank.steps();
        let mut out = Vec::with_capacity(b * steps * 2);
        for h in &pts {
            let h: Vec<[f64; 2]> = h.iter().map(|p| [p[0] as f64, p[1] as f64]).collect();
            let f = if leave_out_exact {
                bank.predict_leaving_out_exact(&h)
            } else {
                bank.predict(&h)
            }
            .map_err(|e| candle_core::Error::Msg(format!("trajectory prior: {e:#}")))?;
            let last = h[k - 1];
            out.extend(
                f.iter()
                    .flat_map(|p| [(p[0] - last[0]) as f32, (p[1] - last[1]) as f32]),
            );
        }
        Tensor::from_vec(out, (b, steps, 2), history_points.device())?
            .to_dtype(history_points.dtype())
            .map(Some)
    }

    pub(crate) fn mode(&self) -> RolloutMode {
        self.mode
    }

    pub(crate) fn steps_per_forward(&self) -> Result<usize> {
        self.future_embed.dim(0)
    }

    /// Predicts the next `steps_per_forward` states from a window of `history` states, the window
    /// taken as the observed history (with the `neighbour` prior: the rollout's first forward).
    pub fn forward(&self, window: &LatentState) -> Result<LatentState> {
        let plan = self.rollout_plan(window, false)?;
        self.forward_at(window, &plan, 0)
    }

    /// The forward of a rollout whose window ends `first` predicted steps after the history:
    /// `plan` is the rollout's (`rollout_plan`), of whose trajectory prior this forward takes its own
    /// steps (`chunk_prior`).
    pub(crate) fn forward_at(&self, window: &LatentState, plan: &RolloutPlan, first: usize) -> Result<LatentState> {
        let prior = plan
            .prior
            .as_ref()
            .map(|p| chunk_prior(p, first, self.steps_per_forward()?))
            .transpose()?;
        // Before the first prediction the window's latest latent and point are the observed ones
        // either way.
        let anchor = plan.anchor.as_ref().filter(|_| first > 0);
        let points_base = match plan.points_base.as_ref().filter(|_| first > 0) {
            Some(base) => {
                let steps = self.steps_per_forward()?;
                let have = base.dim(1)?;
                if first + steps > have {
                    candle_core::bail!(
                        "the observed trajectory base covers {have} steps; steps {} to {} were asked",
                        first + 1,
                        first + steps
                    );
                }
                Some(base.narrow(1, first, steps)?)
            }
            None => None,
        };
        self.forward_with_prior(
            window,
            first,
            prior.as_ref(),
            points_base.as_ref(),
            anchor,
            &plan.observed_context,
        )
    }

    /// `forward` with this forward's slice of the rollout's trajectory prior ([b, steps, 2]
    /// displacements from the window's last point, `chunk_prior`; `None` for constant velocity), the
    /// points the trajectory residual is added to when they are fixed by the observed history
    /// ([b, steps, 2]; `None`: the prior on the window's last point), and the latent grids the
    /// visual residual is added to (`None`: the window's latest).
    fn forward_with_prior(
        &self,
        window: &LatentState,
        first: usize,
        prior: Option<&Tensor>,
        points_base: Option<&Tensor>,
        anchor: Option<&Tensor>,
        observed_context: &std::cell::OnceCell<Tensor>,
    ) -> Result<LatentState> {
        let (b, k, n, _) = window.mid.dims4()?;
        if k != self.history {
            candle_core::bail!("predictor expects a window of {} steps, got {k}", self.history);
        }
        let d = self.time_embed.dim(1)?;
        let steps = self.steps_per_forward()?;

        // (3): fuse the two visual streams and the broadcast point embedding.
        let traj = self
            .phi_traj
            .forward(&self.point_features(&window.points)?)?
            .unsqueeze(2)?; // [b, k, 1, d]
        let x = self
            .phi_mid
            .forward(&window.mid)?
            .add(&self.phi_final.forward(&window.last)?)?;
        let x = broadcast_add(&x, &traj)?;
        // The chunk's depth embedding joins the time embedding, so it costs no full-size pass.
        let time = match &self.depth_embed {
            None => self.time_embed.clone(),
            Some(depth) => {
                let (chunks, chunk) = (depth.dim(0)?, first / steps);
                if chunk >= chunks {
                    candle_core::bail!(
                        "the depth embedding covers {chunks} chunks of {steps} steps; a forward {first} steps in was asked"
                    );
                }
                self.time_embed.broadcast_add(&depth.narrow(0, chunk, 1)?)?
            }
        };
        let x = broadcast_add(&x, &time.unsqueeze(1)?)?;
        let x = broadcast_add(&x, &self.space_embed)?;
        let mut x = x;
        for block in &self.blocks {
            x = block.forward(&x)?;
        }

        // Context at the latest step, made step-specific by the future-step embeddings.
        let context = x.narrow(1, k - 1, 1)?; // [b, 1, n, d]
        let mut steps_repr = broadcast_add(&context, &self.future_embed.unsqueeze(1)?)?; // [b, s, n, d]
        if let Some(layer) = &self.observed_layer {
            if first == 0 {
                // The first forward's window is the observed one; a plan serves one rollout.
                if observed_context.set(context.clone()).is_err() {
                    candle_core::bail!("this rollout plan's first forward ran twice");
                }
            } else {
                let observed = observed_context
                    .get()
                    .ok_or_else(|| candle_core::Error::Msg("a later forward ran before the rollout's first".into()))?;
                if observed.dims() != context.dims() {
                    candle_core::bail!(
                        "the observed context is {:?}, this forward's {:?}",
                        observed.dims(),
                        context.dims()
                    );
                }
                steps_repr = broadcast_add(&steps_repr, &layer.forward(observed)?)?;
            }
        }

        // (5)-(7): residual on the constant-velocity estimate (or on the neighbour prior).
        let p_last = window.points.narrow(1, k - 1, 1)?; // [b, 1, 2]
        let velocity = p_last.sub(&window.points.narrow(1, k - 2, 1)?)?;
        let pooled = match &self.traj_pool {
            None => steps_repr.mean(2)?,
            Some(pool) => pool.forward(&steps_repr)?,
        };
        let pooled = self.traj_norm.forward(&pooled)?; // [b, s, d]
        let head = head_point_features(
            self.head_features,
            &window.points,
            &p_last,
            &velocity,
            self.velocity_scale,
        )?; // [b, 1, f]
        let feats = Tensor::cat(&[&pooled, &head.broadcast_as((b, steps, head.dim(2)?))?], 2)?;
        let residual = self.traj_mlp.forward(&feats)?;
        let base = match (points_base, self.prior_kind, prior) {
            (Some(fixed), _, _) => fixed.clone(),
            (None, TrajPrior::ConstantVelocity, None) => constant_velocity(&p_last, &velocity, steps)?,
            (None, TrajPrior::Neighbour, Some(d)) => {
                if d.dims() != [b, steps, 2] {
                    candle_core::bail!("the trajectory prior is {:?}, expected [{b}, {steps}, 2]", d.dims());
                }
                p_last.broadcast_add(d)?
            }
            (None, kind, _) => candle_core::bail!("a {kind:?} predictor was given the wrong trajectory prior"),
        };
        let points = base.add(&residual)?;

        // (4): residual on the latest latent.
        let v = match &self.visual_action {
            None => steps_repr,
            Some((layer, centres)) => {
                let feats = tip_features(&points.detach(), &p_last, centres, self.velocity_scale)?;
                steps_repr.add(&layer.forward(&feats)?)?
            }
        };
        let mut v = v.reshape((b * steps, n, d))?;
        for block in &self.visual_blocks {
            v = block.forward(&v, None)?;
        }
        let delta = self.visual_out.forward(&self.visual_norm.forward(&v)?)?;
        let delta = delta.reshape((b, steps, n, delta.dim(D::Minus1)?))?;
        let base = match anchor {
            Some(a) => a.clone(),
            None => window.narrow_steps(k - 1, 1)?.grids()?, // [b, 1, n, 2de]
        };
        let grids = broadcast_add(&delta, &base)?;

        LatentState::from_grids(&grids, points)
    }
}

impl Predictor {
    /// Per step [2 (p_t - 0.5), s (p_t - p_{t-1})] with p_0's velocity taken as 0: [b, k, 2] -> [b, k, 4].
    fn point_features(&self, points: &Tensor) -> Result<Tensor> {
        let k = points.dim(1)?;
        let prev = Tensor::cat(&[&points.narrow(1, 0, 1)?, &points.narrow(1, 0, k - 1)?], 1)?;
        let velocity = (points.sub(&prev)? * self.velocity_scale)?;
        Tensor::cat(&[&points.affine(2.0, -1.0)?, &velocity], 2)
    }
}

/// Width of `tip_features`.
pub(crate) const TIP_FEATURES: usize = 5;

/// The variables of the visual head's tip layer (`visual_head_action = "tip"`).
pub(crate) const VISUAL_ACTION: [&str; 2] = ["visual_head.action.weight", "visual_head.action.bias"];

/// The `depth_embedding` parameter's name in a predictor's weights file.
pub(crate) const DEPTH_EMBED: &str = "depth_embed";

/// The `observed_context` layer's name in a chunked predictor's weights file (`.weight`, no bias).
pub(crate) const OBSERVED_CONTEXT: &str = "observed_context";

/// Centres of a side x side token grid, row-major, as (x, y) in [0, 1]: [side * side, 2]. Frames
/// are resized to the model's square without a crop, so normalised points map onto them directly.
fn token_centres(side: usize, device: &candle_core::Device) -> Result<Tensor> {
    let centres: Vec<f32> = (0..side * side)
        .flat_map(|i| {
            [
                ((i % side) as f32 + 0.5) / side as f32,
                ((i / side) as f32 + 0.5) / side as f32,
            ]
        })
        .collect();
    Tensor::from_vec(centres, (side * side, 2), device)
}

/// Per token of each forecast step, where the forecast tip lies from the token's patch and how far it
/// moved: [dx, dy, exp(-(dx^2 + dy^2) / 2), s mx, s my], with (dx, dy) = (p_hat - centre) in patches
/// and (mx, my) = p_hat - p_K. `points` [b, s, 2], `p_last` [b, 1, 2], `centres` [n, 2] -> [b, s, n, 5].
fn tip_features(points: &Tensor, p_last: &Tensor, centres: &Tensor, velocity_scale: f64) -> Result<Tensor> {
    let (b, s, _) = points.dims3()?;
    let n = centres.dim(0)?;
    let side = (n as f64).sqrt();
    let offset = points
        .unsqueeze(2)?
        .broadcast_sub(&centres.unsqueeze(0)?.unsqueeze(0)?)?
        .affine(side, 0.0)?; // [b, s, n, 2]
    let near = (offset.sqr()?.sum_keepdim(3)? * -0.5)?.exp()?; // [b, s, n, 1]
    let moved = (points.broadcast_sub(p_last)? * velocity_scale)?
        .unsqueeze(2)?
        .broadcast_as((b, s, n, 2))?;
    Tensor::cat(&[&offset, &near, &moved.contiguous()?], 3)
}

/// The point features the trajectory head reads beside the pooled context (`PointFeatures`), from a
/// window's points [b, k, 2] -> [b, 1, width].
/// `p_last` and `velocity` ([b, 1, 2]) are p_K and v_K of `points`, as the forward already has them.
fn head_point_features(
    kind: PointFeatures,
    points: &Tensor,
    p_last: &Tensor,
    velocity: &Tensor,
    velocity_scale: f64,
) -> Result<Tensor> {
    let (b, k, _) = points.dims3()?;
    match kind {
        PointFeatures::Raw => Tensor::cat(&[p_last, velocity], 2),
        PointFeatures::Scaled => Tensor::cat(&[&p_last.affine(2.0, -1.0)?, &(velocity * velocity_scale)?], 2),
        PointFeatures::History => {
            let steps_v = points.narrow(1, 1, k - 1)?.sub(&points.narrow(1, 0, k - 1)?)?;
            let steps_v = (steps_v * velocity_scale)?.reshape((b, 1, 2 * (k - 1)))?;
            Tensor::cat(&[&p_last.affine(2.0, -1.0)?, &steps_v], 2)
        }
    }
}

/// The checkpoint name of the trajectory head's first layer, the one layer whose input width depends
/// on `traj_head_features`.
pub(crate) const TRAJ_HEAD_FIRST_WEIGHT: &str = "traj_head.mlp.fc1.weight";

/// The checkpoint names of the trajectory head's output layer (zeroed when a bundle's prior changes).
pub(crate) const TRAJ_HEAD_OUTPUT: [&str; 2] = ["traj_head.mlp.fc2.weight", "traj_head.mlp.fc2.bias"];

/// The trajectory head's first-layer weight of a `Scaled` head ([hidden, d + 4]), rewritten for a
/// `History` head ([hidden, d + 2 history]) that computes the same function: both read the pooled
/// context and 2 (p_K - 0.5) first, and `History`'s last pair is `Scaled`'s s v_K, so those columns
/// are kept and the columns of s v_2 .. s v_{K-1} start at zero. Training the widened head then
/// starts where the trained one stands instead of from a fresh first layer.
pub(crate) fn widen_traj_head_to_history(weight: &Tensor, d: usize, history: usize) -> Result<Tensor> {
    if history < 2 {
        candle_core::bail!("a window of {history} steps has no velocity to widen the trajectory head with");
    }
    let (hidden, width) = weight.dims2()?;
    let scaled = d + PointFeatures::Scaled.width(history);
    if width != scaled {
        candle_core::bail!(
            "{TRAJ_HEAD_FIRST_WEIGHT} is [{hidden}, {width}], a `scaled` head reads [{hidden}, {scaled}]"
        );
    }
    let zeros = Tensor::zeros((hidden, 2 * (history - 2)), weight.dtype(), weight.device())?;
    Tensor::cat(&[&weight.narrow(1, 0, d + 2)?, &zeros, &weight.narrow(1, d + 2, 2)?], 1)
}

/// Forward `first / steps`'s slice of a rollout prior `plan` ([b, H, 2] displacements of steps
/// 1..H from the history's last point): the displacements of steps first+1 .. first+steps from step
/// `first` (the window's last point after `first` predicted steps), [b, steps, 2]. Re-anchoring on
/// the window's own last point keeps a rollout whose residuals are zero exactly on the plan.
pub(crate) fn chunk_prior(plan: &Tensor, first: usize, steps: usize) -> Result<Tensor> {
    let have = plan.dim(1)?;
    if first + steps > have {
        candle_core::bail!(
            "the trajectory prior covers {have} steps; steps {} to {} were asked",
            first + 1,
            first + steps
        );
    }
    let part = plan.narrow(1, first, steps)?;
    if first == 0 {
        return Ok(part);
    }
    part.broadcast_sub(&plan.narrow(1, first - 1, 1)?)
}

/// Equation (6): p_K + j (p_K - p_{K-1}) for j = 1..steps. p_last, velocity: [b, 1, 2] -> [b, steps, 2].
pub(crate) fn constant_velocity(p_last: &Tensor, velocity: &Tensor, steps: usize) -> Result<Tensor> {
    let j: Vec<f32> = (1..=steps).map(|j| j as f32).collect();
    let j = Tensor::from_vec(j, (1, steps, 1), p_last.device())?.to_dtype(p_last.dtype())?;
    p_last.broadcast_add(&velocity.broadcast_mul(&j)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn a_chunks_prior_is_its_steps_of_the_plan_re_anchored_on_the_step_before() {
        // Plan: displacements of steps 1..6 from p_K, for one clip.
        let plan: Vec<f32> = (1..=6)
            .flat_map(|j| [j as f32 * 0.01, (j * j) as f32 * 0.001])
            .collect();
        let plan = Tensor::from_vec(plan, (1, 6, 2), &Device::Cpu).unwrap();
        let flat = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let first = flat(chunk_prior(&plan, 0, 3).unwrap());
        assert_eq!(first, flat(plan.narrow(1, 0, 3).unwrap()));
        let second = flat(chunk_prior(&plan, 3, 3).unwrap());
        // Step 3 + i from step 3: (0.01 i, 0.001 ((3 + i)^2 - 9)).
        for i in 1..=3 {
            let (dx, dy) = (second[2 * (i - 1)], second[2 * (i - 1) + 1]);
            assert!((dx - 0.01 * i as f32).abs() < 1e-6, "{second:?}");
            assert!((dy - 0.001 * ((3 + i) * (3 + i) - 9) as f32).abs() < 1e-6, "{second:?}");
        }
        assert!(chunk_prior(&plan, 4, 3).is_err());
    }

    /// A seeded chunked tiny predictor as the preset has it and one with `option` applied to its
    /// config (the same weights: the seed is the same), with a history window of random latents whose
    /// points move by (0.02, 0) a step, from (0.30, 0.40) to p_K = (0.38, 0.40).
    fn predictor_pair(
        option: impl Fn(&mut crate::model::ModelConfig),
    ) -> (Predictor, Predictor, LatentState, impl Fn() -> Tensor) {
        use crate::model::init::seeded_var_builder;
        use crate::model::ModelConfig;
        use candle_nn::VarMap;
        let dev = Device::Cpu;
        let mut cfg = ModelConfig::tiny();
        let build = |cfg: &ModelConfig| {
            let vars = VarMap::new();
            Predictor::new(
                &cfg.predictor,
                &cfg.encoder,
                &cfg.rollout,
                RolloutMode::Chunked,
                seeded_var_builder(&vars, 7, &dev),
            )
            .unwrap()
        };
        let plain = build(&cfg);
        option(&mut cfg);
        let changed = build(&cfg);
        let (n, d) = (cfg.encoder.tokens_per_grid(), cfg.encoder.hidden_size);
        let grid = move || Tensor::randn(0f32, 1.0, (1, 5, n, d), &Device::Cpu).unwrap();
        let pts: Vec<f32> = (0..5).flat_map(|t| [0.3 + 0.02 * t as f32, 0.4]).collect();
        let history = LatentState {
            mid: grid(),
            last: grid(),
            points: Tensor::from_vec(pts, (1, 5, 2), &dev).unwrap(),
        };
        (plain, changed, history, grid)
    }

    use crate::model::max_diff;

    #[test]
    fn an_observed_residual_base_changes_only_the_later_chunks_by_the_base() {
        use crate::model::state::slide_window;
        let (latest, observed, history, grid) =
            predictor_pair(|cfg| cfg.predictor.visual_residual_base = VisualBase::Observed);
        let (plan_l, plan_o) = (
            latest.rollout_plan(&history, false).unwrap(),
            observed.rollout_plan(&history, false).unwrap(),
        );
        let first_l = latest.forward_at(&history, &plan_l, 0).unwrap();
        let first_o = observed.forward_at(&history, &plan_o, 0).unwrap();
        assert_eq!(max_diff(&first_l.grids().unwrap(), &first_o.grids().unwrap()), 0.0);
        // The same window after the first chunk: the second chunks differ by exactly the bases.
        // Fed back: the first chunk's points, and latents unlike the history's (a trained head moves
        // them; this seeded one barely does), so that the two bases differ by O(1).
        let (fm, fl) = (grid().narrow(1, 0, 3).unwrap(), grid().narrow(1, 0, 3).unwrap());
        let fed = LatentState {
            mid: fm,
            last: fl,
            points: first_l.points.clone(),
        };
        let window = slide_window(&history, &fed).unwrap();
        let second_l = latest.forward_at(&window, &plan_l, 3).unwrap();
        let second_o = observed.forward_at(&window, &plan_o, 3).unwrap();
        let base_gap = history
            .narrow_steps(4, 1)
            .unwrap()
            .grids()
            .unwrap()
            .sub(&window.narrow_steps(4, 1).unwrap().grids().unwrap())
            .unwrap();
        let got = second_o.grids().unwrap().sub(&second_l.grids().unwrap()).unwrap();
        let off = max_diff(&got, &base_gap.broadcast_as(got.shape()).unwrap());
        assert!(off < 1e-5, "{off}");
        assert!(
            max_diff(&base_gap, &base_gap.zeros_like().unwrap()) > 1.0,
            "the bases must differ"
        );
        assert_eq!(max_diff(&second_l.points, &second_o.points), 0.0);
    }

    /// `traj_residual_base = "observed"`: the first chunk is the chained one's; a later chunk's points
    /// differ from the chained ones by exactly the difference of the two bases (constant velocity
    /// from the fed-back window, against p_K + (first + j) v_K from the observed one), and its latents
    /// not at all.
    #[test]
    fn an_observed_trajectory_base_moves_the_later_chunks_by_the_base_alone() {
        use crate::model::state::slide_window;
        let dev = Device::Cpu;
        let (chained, observed, history, _) =
            predictor_pair(|cfg| cfg.predictor.traj_residual_base = TrajBase::Observed);
        let (plan_c, plan_o) = (
            chained.rollout_plan(&history, false).unwrap(),
            observed.rollout_plan(&history, false).unwrap(),
        );
        let first_c = chained.forward_at(&history, &plan_c, 0).unwrap();
        let first_o = observed.forward_at(&history, &plan_o, 0).unwrap();
        assert_eq!(max_diff(&first_c.points, &first_o.points), 0.0);
        assert_eq!(max_diff(&first_c.grids().unwrap(), &first_o.grids().unwrap()), 0.0);
        // Fed back: three points that turn away from the observed motion, so the bases differ.
        let turned: Vec<f32> = [[0.40, 0.43], [0.41, 0.47], [0.41, 0.52]].concat();
        let fed = LatentState {
            mid: first_c.mid.clone(),
            last: first_c.last.clone(),
            points: Tensor::from_vec(turned, (1, 3, 2), &dev).unwrap(),
        };
        let window = slide_window(&history, &fed).unwrap();
        let second_c = chained.forward_at(&window, &plan_c, 3).unwrap();
        let second_o = observed.forward_at(&window, &plan_o, 3).unwrap();
        let j = Tensor::new(&[[[1f32], [2.], [3.]]], &dev).unwrap();
        // Chained: (0.41, 0.52) + j (0, 0.05); observed: (0.38, 0.40) + (3 + j) (0.02, 0).
        let chained_base = Tensor::new(&[[[0.41f32, 0.52]]], &dev)
            .unwrap()
            .broadcast_add(&j.broadcast_mul(&Tensor::new(&[[[0f32, 0.05]]], &dev).unwrap()).unwrap())
            .unwrap();
        let observed_base = Tensor::new(&[[[0.38f32, 0.40]]], &dev)
            .unwrap()
            .broadcast_add(
                &j.affine(1.0, 3.0)
                    .unwrap()
                    .broadcast_mul(&Tensor::new(&[[[0.02f32, 0.0]]], &dev).unwrap())
                    .unwrap(),
            )
            .unwrap();
        let want = second_c.points.sub(&chained_base).unwrap().add(&observed_base).unwrap();
        let off = max_diff(&second_o.points, &want);
        assert!(off < 1e-5, "{off}");
        assert!(max_diff(&chained_base, &observed_base) > 0.1, "the bases must differ");
        assert_eq!(max_diff(&second_c.grids().unwrap(), &second_o.grids().unwrap()), 0.0);
    }

    #[test]
    fn head_point_features_are_the_documented_ones() {
        // Window of 5 points: x = 0.1 t^2 (accelerating), y = 0.5 - 0.05 t.
        let pts: Vec<f32> = (0..5)
            .flat_map(|t| [0.1 * (t * t) as f32 / 4.0, 0.5 - 0.05 * t as f32])
            .collect();
        let points = Tensor::from_vec(pts.clone(), (1, 5, 2), &Device::Cpu).unwrap();
        let p_last = points.narrow(1, 4, 1).unwrap();
        let velocity = p_last.sub(&points.narrow(1, 3, 1).unwrap()).unwrap();
        let get = |kind| -> Vec<f32> {
            head_point_features(kind, &points, &p_last, &velocity, 20.0)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        let (p5, p4) = ([pts[8], pts[9]], [pts[6], pts[7]]);
        let v5 = [p5[0] - p4[0], p5[1] - p4[1]];
        let close = |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        assert!(close(&get(PointFeatures::Raw), &[p5[0], p5[1], v5[0], v5[1]]));
        let centred = [2.0 * p5[0] - 1.0, 2.0 * p5[1] - 1.0];
        assert!(close(
            &get(PointFeatures::Scaled),
            &[centred[0], centred[1], 20.0 * v5[0], 20.0 * v5[1]]
        ));
        let mut want = centred.to_vec();
        for t in 1..5 {
            want.push(20.0 * (pts[2 * t] - pts[2 * t - 2]));
            want.push(20.0 * (pts[2 * t + 1] - pts[2 * t - 1]));
        }
        let history = get(PointFeatures::History);
        assert!(close(&history, &want), "{history:?} vs {want:?}");
        assert_eq!(history.len(), PointFeatures::History.width(5));
    }

    #[test]
    fn a_widened_history_head_is_the_same_function_as_the_scaled_one() {
        use crate::model::init::seeded_var_builder;
        use crate::model::ModelConfig;
        use candle_nn::VarMap;
        let dev = Device::Cpu;
        let mut cfg = ModelConfig::tiny();
        cfg.predictor.traj_head_features = PointFeatures::Scaled;
        let build = |cfg: &ModelConfig, vb: VarBuilder| {
            Predictor::new(&cfg.predictor, &cfg.encoder, &cfg.rollout, RolloutMode::Chunked, vb).unwrap()
        };
        let vars = VarMap::new();
        let scaled = build(&cfg, seeded_var_builder(&vars, 5, &dev));
        // A head whose first layer is not small, so that a misplaced column shows in the output.
        let max_abs = |t: Tensor| -> f32 { t.abs().unwrap().max_all().unwrap().to_scalar().unwrap() };
        let mut tensors: std::collections::HashMap<String, Tensor> = vars
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        let big = Tensor::randn(0f32, 0.5, tensors[TRAJ_HEAD_FIRST_WEIGHT].shape(), &dev).unwrap();
        vars.data().lock().unwrap()[TRAJ_HEAD_FIRST_WEIGHT].set(&big).unwrap();

        let (d, k) = (cfg.predictor.hidden_size, cfg.rollout.history);
        tensors.insert(
            TRAJ_HEAD_FIRST_WEIGHT.into(),
            widen_traj_head_to_history(&big, d, k).unwrap(),
        );
        let mut wide_cfg = cfg.clone();
        wide_cfg.predictor.traj_head_features = PointFeatures::History;
        let history = build(
            &wide_cfg,
            VarBuilder::from_tensors(tensors, candle_core::DType::F32, &dev),
        );

        let (n, de) = (cfg.encoder.tokens_per_grid(), cfg.encoder.hidden_size);
        // Points that accelerate, so that every velocity of the window differs from v_K.
        let pts: Vec<f32> = (0..2 * k)
            .flat_map(|t| [0.2 + 0.01 * (t * t) as f32, 0.6 - 0.03 * t as f32])
            .collect();
        let window = LatentState {
            mid: Tensor::randn(0f32, 1.0, (2, k, n, de), &dev).unwrap(),
            last: Tensor::randn(0f32, 1.0, (2, k, n, de), &dev).unwrap(),
            points: Tensor::from_vec(pts, (2, k, 2), &dev).unwrap(),
        };
        let a = scaled.forward(&window).unwrap().points;
        let b = history.forward(&window).unwrap().points;
        let diff = max_abs(a.sub(&b).unwrap());
        assert!(diff < 1e-6, "widened head differs by {diff}");
        let cv = constant_velocity(
            &window.points.narrow(1, k - 1, 1).unwrap(),
            &window
                .points
                .narrow(1, k - 1, 1)
                .unwrap()
                .sub(&window.points.narrow(1, k - 2, 1).unwrap())
                .unwrap(),
            a.dim(1).unwrap(),
        )
        .unwrap();
        let residual = max_abs(a.sub(&cv).unwrap());
        assert!(
            residual > 1e-3,
            "the head's residual ({residual}) is too small for the test to see a misplaced column"
        );
        assert!(widen_traj_head_to_history(&big.narrow(1, 0, d + 3).unwrap(), d, k).is_err());
        assert!(widen_traj_head_to_history(&big, d, 1).is_err());
    }

    #[test]
    fn a_fresh_attention_pool_is_the_mean_and_learns_to_weight() {
        use candle_nn::VarMap;
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, candle_core::DType::F32, &dev);
        let pool = AttentionPool::new(8, 2, vb).unwrap();
        let tokens = Tensor::randn(0f32, 1.0, (2, 3, 5, 8), &dev).unwrap();
        let diff = |a: &Tensor, b: &Tensor| -> f32 {
            a.sub(b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap()
        };
        let mean = tokens.mean(2).unwrap();
        assert!(diff(&pool.forward(&tokens).unwrap(), &mean) < 1e-6);

        // The query starts at zero but gets a gradient, and once moved the pool is no longer the mean.
        let loss = pool.forward(&tokens).unwrap().sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let query = vars
            .get(
                (8, 8),
                "query.weight",
                candle_nn::Init::Const(0.0),
                candle_core::DType::F32,
                &dev,
            )
            .unwrap();
        let g = grads.get(&query).expect("the query weight gets a gradient");
        assert!(g.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        let data = vars.data().lock().unwrap();
        data["query.weight"]
            .set(&Tensor::randn(0f32, 1.0, (8, 8), &dev).unwrap())
            .unwrap();
        drop(data);
        assert!(diff(&pool.forward(&tokens).unwrap(), &mean) > 1e-3);
    }

    /// `depth_embedding`: the embedding's row for a chunk changes that chunk's forward alone (here
    /// only row 2 is not zero, so chunks 1, 2, 4 and 5 forecast what the predictor without it does),
    /// a forward past the rollout's chunks is refused, and the row gets a gradient.
    #[test]
    fn a_depth_embedding_changes_only_its_own_chunk() {
        let (plain, mut deep, history, _) = predictor_pair(|cfg| cfg.predictor.depth_embedding = true);
        let d = plain.time_embed.dim(1).unwrap();
        let row = Tensor::randn(0f32, 1.0, (1, d), &Device::Cpu).unwrap();
        let zeros = Tensor::zeros((2, d), candle_core::DType::F32, &Device::Cpu).unwrap();
        let table = candle_core::Var::from_tensor(&Tensor::cat(&[&zeros, &row, &zeros], 0).unwrap()).unwrap();
        assert_eq!(deep.depth_embed.as_ref().unwrap().dims(), [5, d]);
        deep.depth_embed = Some(table.as_tensor().clone());
        let (plan_p, plan_d) = (
            plain.rollout_plan(&history, false).unwrap(),
            deep.rollout_plan(&history, false).unwrap(),
        );
        for first in [0, 3, 6, 9, 12] {
            let a = plain.forward_at(&history, &plan_p, first).unwrap();
            let b = deep.forward_at(&history, &plan_d, first).unwrap();
            let (points, grids) = (
                max_diff(&a.points, &b.points),
                max_diff(&a.grids().unwrap(), &b.grids().unwrap()),
            );
            if first == 6 {
                assert!(points > 1e-6 && grids > 1e-6, "chunk 3: {points} {grids}");
                let loss = b.points.sum_all().unwrap().add(&b.last.sum_all().unwrap()).unwrap();
                let grads = loss.backward().unwrap();
                let g = grads
                    .get(table.as_tensor())
                    .expect("the depth embedding gets a gradient");
                let (own, others) = (
                    g.narrow(0, 2, 1).unwrap().abs().unwrap().max_all().unwrap(),
                    g.narrow(0, 0, 2).unwrap().abs().unwrap().max_all().unwrap(),
                );
                assert!(own.to_scalar::<f32>().unwrap() > 0.0);
                assert_eq!(others.to_scalar::<f32>().unwrap(), 0.0);
            } else {
                assert_eq!((points, grids), (0.0, 0.0), "first = {first}");
            }
        }
        let err = deep.forward_at(&history, &plan_d, 15).unwrap_err().to_string();
        assert!(err.contains("depth embedding covers 5 chunks"), "{err}");
    }

    /// `observed_context`: the first forward is unchanged and leaves its context in the plan; a later
    /// forward adds the layer's image of that context, whatever its own window holds, and the layer
    /// gets a gradient from it; a plan serves one rollout, in order.
    #[test]
    fn later_chunks_read_the_first_forwards_context_through_the_observed_layer() {
        let (plain, mut anchored, history, _) = predictor_pair(|cfg| cfg.predictor.observed_context = true);
        let d = plain.time_embed.dim(1).unwrap();
        let weight = candle_core::Var::from_tensor(&Tensor::randn(0f32, 0.1, (d, d), &Device::Cpu).unwrap()).unwrap();
        anchored.observed_layer = Some(Linear::from_tensors(weight.as_tensor().clone(), None).unwrap());
        let (plan_p, plan_a) = (
            plain.rollout_plan(&history, false).unwrap(),
            anchored.rollout_plan(&history, false).unwrap(),
        );
        let err = anchored.forward_at(&history, &plan_a, 3).unwrap_err().to_string();
        assert!(err.contains("before the rollout's first"), "{err}");
        let a = plain.forward_at(&history, &plan_p, 0).unwrap();
        let b = anchored.forward_at(&history, &plan_a, 0).unwrap();
        assert_eq!(max_diff(&a.points, &b.points), 0.0);
        assert_eq!(max_diff(&a.grids().unwrap(), &b.grids().unwrap()), 0.0);
        // The second chunk's window: the history slid by the first chunk's forecast.
        let window = crate::model::state::slide_window(&history, &b).unwrap();
        let a2 = plain.forward_at(&window, &plan_p, 3).unwrap();
        let b2 = anchored.forward_at(&window, &plan_a, 3).unwrap();
        assert!(max_diff(&a2.points, &b2.points) > 1e-6);
        assert!(max_diff(&a2.grids().unwrap(), &b2.grids().unwrap()) > 1e-6);
        let loss = b2.points.sum_all().unwrap().add(&b2.last.sum_all().unwrap()).unwrap();
        let grads = loss.backward().unwrap();
        let g = grads
            .get(weight.as_tensor())
            .expect("the observed layer gets a gradient");
        assert!(g.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        let err = anchored.forward_at(&history, &plan_a, 0).unwrap_err().to_string();
        assert!(err.contains("first forward ran twice"), "{err}");
        // One-shot prediction has one forward: no layer.
        let mut cfg = crate::model::ModelConfig::tiny();
        cfg.predictor.observed_context = true;
        let vars = candle_nn::VarMap::new();
        let oneshot = Predictor::new(
            &cfg.predictor,
            &cfg.encoder,
            &cfg.rollout,
            RolloutMode::Oneshot,
            crate::model::init::seeded_var_builder(&vars, 7, &Device::Cpu),
        )
        .unwrap();
        assert!(oneshot.observed_layer.is_none());
    }

    #[test]
    fn tip_features_say_which_patch_holds_the_tip_and_how_far_it_moved() {
        let dev = Device::Cpu;
        let centres = token_centres(4, &dev).unwrap();
        // The centre of the token in row 1, column 2 of a 4 x 4 grid.
        let points = Tensor::from_vec(vec![0.625f32, 0.375], (1, 1, 2), &dev).unwrap();
        let p_last = Tensor::from_vec(vec![0.6f32, 0.4], (1, 1, 2), &dev).unwrap();
        let f = tip_features(&points, &p_last, &centres, 20.0).unwrap();
        assert_eq!(f.dims(), [1, 1, 16, TIP_FEATURES]);
        let f: Vec<Vec<f32>> = f.squeeze(0).unwrap().squeeze(0).unwrap().to_vec2().unwrap();
        let at = 4 + 2;
        assert!(f[at][0].abs() < 1e-6 && f[at][1].abs() < 1e-6 && (f[at][2] - 1.0).abs() < 1e-6);
        // One patch to the left: the tip is one patch to its right, e^-0.5 near.
        assert!((f[at - 1][0] - 1.0).abs() < 1e-5 && f[at - 1][1].abs() < 1e-5);
        assert!((f[at - 1][2] - (-0.5f32).exp()).abs() < 1e-5);
        for row in &f {
            assert!((row[3] - 0.5).abs() < 1e-5 && (row[4] + 0.5).abs() < 1e-5, "{row:?}");
        }
    }

    #[test]
    fn a_fresh_tip_action_forecasts_what_the_bundle_did_and_gets_a_gradient() {
        use crate::model::init::seeded_var_builder;
        use crate::model::ModelConfig;
        use candle_nn::VarMap;
        let dev = Device::Cpu;
        let cfg = ModelConfig::tiny();
        let mut tip_cfg = cfg.clone();
        tip_cfg.predictor.visual_head_action = VisualAction::Tip;
        let build = |cfg: &ModelConfig, vb: VarBuilder| {
            Predictor::new(&cfg.predictor, &cfg.encoder, &cfg.rollout, RolloutMode::Chunked, vb).unwrap()
        };
        let vars = VarMap::new();
        let plain = build(&cfg, seeded_var_builder(&vars, 5, &dev));
        let tip = build(&tip_cfg, seeded_var_builder(&vars, 5, &dev));
        let (k, n, de) = (
            cfg.rollout.history,
            cfg.encoder.tokens_per_grid(),
            cfg.encoder.hidden_size,
        );
        let pts: Vec<f32> = (0..2 * k).flat_map(|t| [0.3 + 0.02 * t as f32, 0.5]).collect();
        let window = LatentState {
            mid: Tensor::randn(0f32, 1.0, (2, k, n, de), &dev).unwrap(),
            last: Tensor::randn(0f32, 1.0, (2, k, n, de), &dev).unwrap(),
            points: Tensor::from_vec(pts, (2, k, 2), &dev).unwrap(),
        };
        let max_abs = |t: Tensor| -> f32 { t.abs().unwrap().max_all().unwrap().to_scalar().unwrap() };
        let a = plain.forward(&window).unwrap();
        let b = tip.forward(&window).unwrap();
        assert!(max_abs(a.last.sub(&b.last).unwrap()) < 1e-6);
        assert!(max_abs(a.points.sub(&b.points).unwrap()) < 1e-6);

        // The layer starts at zero but its weight gets a gradient from the frames.
        let loss = b.last.sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let data = vars.data().lock().unwrap();
        let weight = data["visual_head.action.weight"].as_tensor().clone();
        assert_eq!(max_abs(weight.clone()), 0.0);
        let g = grads.get(&weight).expect("the tip layer gets a gradient");
        assert!(max_abs(g.clone()) > 0.0);
    }
}
