//! Model configuration: plain serde structs with named presets.
//!
//! Every number the paper gives (history 5, chunk 3, horizon 15) is a field whose default is the
//! paper's value. Where the paper is silent (mid-layer tap, predictor and decoder sizes) the value is a
//! documented choice; see README.md, "The model", under "Presets".

use serde::{Deserialize, Serialize};

/// The frozen SurgMotion / V-JEPA 2 ViT.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// Square input side in pixels (frames are resized to it).
    pub image_size: usize,
    /// Square patch side in pixels.
    pub patch_size: usize,
    /// Frames per tubelet; the patch embedding is a (tubelet, patch, patch) Conv3d done as one matmul.
    pub tubelet_size: usize,
    /// Image channels (3, RGB).
    pub in_channels: usize,
    /// Token width.
    pub hidden_size: usize,
    /// Transformer blocks.
    pub num_layers: usize,
    /// Attention heads per block.
    pub num_heads: usize,
    /// Hidden width of each block's MLP.
    pub mlp_hidden_size: usize,
    /// Whether the qkv projection has a bias.
    pub qkv_bias: bool,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f64,
    /// Base of the 3D rotary position embedding.
    pub rope_theta: f64,
    /// 0-based index of the block whose output is the mid-layer grid (passed through the final norm,
    /// as the reference multilevel wrapper does). The paper does not say which layer it taps.
    pub mid_layer: usize,
    /// Per-channel normalisation applied to RGB in [0, 1] before the patch embedding.
    pub image_mean: [f32; 3],
    /// Per-channel standard deviation of that normalisation.
    pub image_std: [f32; 3],
}

impl EncoderConfig {
    pub(crate) fn grid_side(&self) -> usize {
        self.image_size / self.patch_size
    }
    /// Tokens in one spatial grid (one temporal position).
    pub fn tokens_per_grid(&self) -> usize {
        self.grid_side() * self.grid_side()
    }
    pub(crate) fn head_dim(&self) -> usize {
        self.hidden_size / self.num_heads
    }
    pub(crate) fn patch_dim(&self) -> usize {
        self.in_channels * self.tubelet_size * self.patch_size * self.patch_size
    }
}

/// How the grid of history step t is made from frames; see `encoder::causal_step_clips`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CausalRule {
    /// Step t encodes the clip (frame t-1, frame t); step 1 duplicates frame 1. Needs tubelet 2.
    PreviousAndCurrent,
    /// Step t encodes frame t repeated `tubelet_size` times.
    RepeatCurrent,
}

impl CausalRule {
    /// The frames (0-based history indices) of step t's clip, in clip order.
    pub(crate) fn clip_frames(self, t: usize, tubelet: usize) -> Vec<usize> {
        match self {
            CausalRule::PreviousAndCurrent => vec![t.saturating_sub(1), t],
            CausalRule::RepeatCurrent => vec![t; tubelet],
        }
    }
}

/// The joint predictor of equations (3)-(7).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictorConfig {
    /// Shared hidden dimension that phi_mid, phi_final and phi_traj project into.
    pub hidden_size: usize,
    /// Stacked (temporal attention, spatial attention) block pairs.
    pub num_layers: usize,
    /// Attention heads per block.
    pub num_heads: usize,
    /// Hidden width of each block's MLP.
    pub mlp_hidden_size: usize,
    /// Hidden width of the MLP phi_traj that embeds a 2-D point.
    pub traj_embed_hidden: usize,
    /// Spatial attention blocks applied to each step-specific representation before the visual head.
    pub(crate) visual_head_layers: usize,
    /// Hidden width of the trajectory head's MLP.
    pub traj_head_hidden: usize,
    /// Points enter phi_traj and the trajectory head as features [2 (p - 0.5), s (p_t - p_{t-1})]:
    /// centred positions and velocities scaled by s, so that per-step motions of a few hundredths of
    /// the frame reach the MLPs at unit scale instead of being drowned by the position.
    pub(crate) traj_velocity_scale: f64,
    /// How the trajectory head sees p_K and v_K beside the pooled context. `raw` (what bundles made
    /// before this field existed hold) passes the normalised point and velocity as they are;
    /// `scaled` passes the same features phi_traj gets, [2 (p_K - 0.5), s v_K]; `history` passes
    /// [2 (p_K - 0.5), s v_2, ..., s v_K], every velocity of the window, so the head reads the
    /// window's whole motion directly instead of only through the pooled context.
    #[serde(default)]
    pub(crate) traj_head_features: PointFeatures,
    /// How the trajectory head pools the step-specific context over the grid. `mean` (the paper's
    /// "spatially pooled", and what bundles made before this field existed hold) averages every token;
    /// `attention` lets a query per future step and head weight the tokens, so the head can read
    /// *where* on the grid something is (the marks the tip heads for), which a mean discards.
    #[serde(default)]
    pub(crate) traj_head_pool: TrajPool,
    /// What the trajectory head's residual is added to. `constant_velocity` (the paper's eq. (6), and
    /// what bundles made before this field existed hold) extrapolates p_K by v_K; `neighbour` (an
    /// option beyond the paper) takes the mean relative future of the `traj_prior_k` training
    /// trajectories whose histories are nearest the forecast's history (`model::neighbours`), from
    /// the bundle's `trajectory_prior.safetensors`. A chunked rollout computes that forecast once
    /// from the observed history and gives chunk j its steps, re-anchored on the window's last point.
    #[serde(default)]
    pub(crate) traj_prior: TrajPrior,
    /// Neighbours averaged by the `neighbour` prior.
    #[serde(default = "default_traj_prior_k")]
    pub(crate) traj_prior_k: usize,
    /// Beyond the default: the weight of the vertical components in the `neighbour` prior's
    /// distance between histories (normalised points, x / width and y / height). 1 (the default,
    /// and what bundles made before this field existed hold) weighs a pixel of vertical difference
    /// width / height times a horizontal one; height / width (0.5625 at 480x270) makes a pixel count
    /// the same either way, as ADE does. Read at load time, like `traj_prior_k`.
    #[serde(
        default = "default_traj_prior_y_scale",
        skip_serializing_if = "is_default_traj_prior_y_scale"
    )]
    pub(crate) traj_prior_y_scale: f64,
    /// What the visual head knows of the forecast's own action. `none` (the paper's eq. (4), and what
    /// bundles made before this field existed hold): only the context and the future-step
    /// embedding. `tip` (an option beyond the paper): each token of step K+j also gets where the
    /// forecast tip p_hat_{K+j} lies relative to the token's patch, and how far it moved from p_K,
    /// through a linear layer that starts at zero, so the head can draw the instrument where the
    /// trajectory head puts it. The points are detached: image losses do not move the trajectory.
    #[serde(default)]
    pub(crate) visual_head_action: VisualAction,
    /// What the visual head's residual is added to. `latest` (the paper's eq. (4), and what bundles
    /// made before this field existed hold): the window's latest latent, which from a chunked
    /// rollout's second chunk on is the model's own prediction, so any blur in it is the base of the
    /// next chunk and compounds. `observed` (an option beyond the paper): every chunk's residual is on
    /// the last observed latent z_K, while the fed-back predictions still fill the window the context
    /// is read from. The first chunk, and one-shot prediction, are the same under both.
    #[serde(default)]
    pub(crate) visual_residual_base: VisualBase,
    /// What the trajectory head's residual is added to from a chunked rollout's second chunk on.
    /// `chained` (what bundles made before this field existed hold): the prior of the chunk's own
    /// window, re-anchored on its last point, which is the model's previous prediction, so every
    /// earlier chunk's residual (and its error) carries into the later ones. `observed` (an option
    /// beyond the paper): the rollout's prior from the observed history, at the chunk's steps, the
    /// same base one-shot prediction has: p_K plus the `neighbour` prior's displacements, or p_K +
    /// (K' - K) v_K for constant velocity. The fed-back points still fill the window the context and
    /// the head's point features are read from. The first chunk, and one-shot, are the same under both.
    #[serde(default)]
    pub(crate) traj_residual_base: TrajBase,
    /// Whether the predictor is told how deep in a chunked rollout a forward is (an option beyond
    /// the paper). `false` (the paper, and what bundles made before this field existed hold): every
    /// chunk runs the same function of its window, so from the third chunk on, when the window holds
    /// only fed-back predictions, the model cannot tell them from observed states. `true`: a learned
    /// vector per chunk (`depth_embed`, [horizon / steps per forward, hidden]) is added to every
    /// token of the fused input, so the model can learn how far to trust a window of its own
    /// predictions. `surgwam convert --depth-embedding` adds it as zeros (the same forecast until
    /// trained). One-shot prediction has one chunk, so it gets one constant vector.
    #[serde(default)]
    pub(crate) depth_embedding: bool,
    /// Whether a chunked rollout's later forwards also read the observed window (an option beyond
    /// the paper). `false` (the paper): from the third chunk on the window holds only the rollout's
    /// own forecasts, so what the observed frames and points said reaches those forwards only
    /// through what earlier chunks made of it, where a one-shot forward reads it directly for every
    /// step. `true`: the first forward's context (the latest step's token grid after the
    /// temporal-spatial blocks, [b, 1, n, hidden]) is kept for the rollout and, through a hidden x
    /// hidden layer (`observed_context.weight`), added to every later forward's step
    /// representations, which both heads read. The first forward, and one-shot prediction, are
    /// unchanged. `surgwam convert --observed-context` adds the layer as zeros (the same forecast
    /// until trained).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub(crate) observed_context: bool,
    pub(crate) layer_norm_eps: f64,
    /// Standard deviation of the output layers of both heads at initialisation. Small, so training
    /// starts at the residual priors (latest latent, constant velocity), but not zero, so gradients
    /// reach every layer from the first step.
    pub(crate) head_init_std: f64,
}

/// The point features the trajectory head reads (see `PredictorConfig::traj_head_features`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum PointFeatures {
    #[default]
    Raw,
    Scaled,
    History,
}

fn default_traj_prior_k() -> usize {
    8
}

fn default_traj_prior_y_scale() -> f64 {
    1.0
}

fn is_default_traj_prior_y_scale(v: &f64) -> bool {
    *v == default_traj_prior_y_scale()
}

/// The prior of the trajectory head's residual (see `PredictorConfig::traj_prior`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum TrajPrior {
    #[default]
    ConstantVelocity,
    Neighbour,
}

/// What the visual head is told of the forecast points (see `PredictorConfig::visual_head_action`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum VisualAction {
    #[default]
    None,
    Tip,
}

/// The visual head's residual base (see `PredictorConfig::visual_residual_base`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum VisualBase {
    #[default]
    Latest,
    Observed,
}

/// The trajectory head's residual base (see `PredictorConfig::traj_residual_base`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum TrajBase {
    #[default]
    Chained,
    Observed,
}

/// Where a rollout ensemble's point noise goes (see `RolloutConfig::ensemble_noise_at`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum EnsembleNoise {
    #[default]
    History,
    Feedback,
}

/// What a rollout ensemble averages (see `RolloutConfig::ensemble_mean`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum EnsembleMean {
    #[default]
    All,
    Points,
}

/// The trajectory head's spatial pooling (see `PredictorConfig::traj_head_pool`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum TrajPool {
    #[default]
    Mean,
    Attention,
}

impl PointFeatures {
    /// Width of the point features beside the pooled context, for a window of `history` steps.
    pub(crate) fn width(self, history: usize) -> usize {
        match self {
            PointFeatures::Raw | PointFeatures::Scaled => 4,
            PointFeatures::History => 2 * history,
        }
    }
}

/// The frozen decoder: latent grid to RGB at model resolution (an RAE-style ViT decoder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecoderConfig {
    /// Token width.
    pub hidden_size: usize,
    /// Transformer blocks.
    pub num_layers: usize,
    /// Attention heads per block.
    pub num_heads: usize,
    /// Hidden width of each block's MLP.
    pub mlp_hidden_size: usize,
    pub(crate) layer_norm_eps: f64,
    /// Pixels by which each token's patch reaches into its neighbours on every side (0: disjoint
    /// patches, the plain RAE decoder). Overlapping patches are blended with linear ramps that sum
    /// to one, so neighbouring tokens agree at their borders and the patch seams a per-token
    /// projection leaves disappear; at most half the patch.
    #[serde(default)]
    pub(crate) patch_overlap: usize,
    /// How forecast latents become frames. The paper decodes each predicted latent on its own
    /// (`direct`); `last_frame_residual` adds the decoded change to the last observed frame.
    #[serde(default)]
    pub(crate) composition: FrameComposition,
    /// With `last_frame_residual`: the decoded change is shrunk towards zero by this much per channel
    /// (soft threshold, RGB in [0, 1]), so the decoder's small reconstruction differences between
    /// the predicted and the observed latent do not blur a still frame. 0 keeps the whole change.
    #[serde(default)]
    pub(crate) composition_deadband: f32,
    /// The learned composer's size, read with `composition = "composer"` (`composer.safetensors`).
    #[serde(default)]
    pub(crate) composer: ComposerConfig,
}

/// The learned frame composer (`model::composer`, beyond the paper): a small ViT that paints a keep
/// map and a tool map over the last observed frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ComposerConfig {
    /// Token width.
    pub hidden_size: usize,
    /// Transformer blocks.
    pub num_layers: usize,
    /// Attention heads per block.
    pub num_heads: usize,
    /// Hidden width of each block's MLP.
    pub mlp_hidden_size: usize,
    /// Whether the instrument pixels of the last frame are moved by the forecast tip displacement
    /// (the tool map); without it the composer only blends the last frame with the decoded one.
    pub moves_tool: bool,
    /// Hidden width of a per-pixel MLP over the last frame, the decoded frame and the moved last
    /// frame whose output is added to the maps' logits, so the maps can follow pixel edges the
    /// 16 px tokens cannot; 0 turns it off.
    pub pixel_hidden: usize,
    /// Whether the tokens also read a learned embedding of the step being composed (how far ahead of
    /// the last observed frame it lies), so the maps can stay with the last frame early on and
    /// change more later.
    pub step_embedding: bool,
    /// Beyond the keep and tool maps: with M > 0 the composer paints, per pixel, a softmax over
    /// M + 2 layers instead, the decoded forecast and the last frame moved by a_k d_j for
    /// a_k = 0, 1/M, ..., 1 of the forecast tip displacement d_j. A rigid instrument that pivots
    /// about its port moves by a fraction of the tip's displacement that grows along the shaft, which
    /// one translation by d_j cannot draw; the fractions can. 0 (the default) keeps the two maps.
    pub motion_layers: usize,
    /// With `motion_layers` or `pivot_layers`: each pixel takes its one most likely layer (the
    /// softmax's arg max) instead of the softmax blend, and training passes the blend's gradient
    /// straight through.
    /// A blend of shifted copies draws an uncertain instrument as a faded ghost spread over the
    /// places it may be; the hard choice draws it once, opaque, where the forecast tip puts it.
    pub hard_layers: bool,
    /// With `motion_layers`: the moved layers are drawn as one warp of the last frame, each pixel
    /// moved by the mean of its layers' fractions a_k weighted by their softmax weights, instead of
    /// the weighted sum of the shifted copies. Where the weights spread over several fractions the
    /// sum draws the instrument as overlapping ghosts; the warp draws it once, sharp, at the mean
    /// displacement (a smooth flow field, as flow-based video predictors use). The decoded layer's
    /// weight is kept as it is. Refused with `hard_layers`, which draws one layer already.
    pub warp_layers: bool,
    /// Pivot layers (beyond `motion_layers`, with which they may be combined): P more layers, each
    /// the last frame moved by the rotation and scaling about a candidate pivot c_k that carries the
    /// last tip onto the forecast one, x' = c_k + z_k (x - c_k) with z_k = (p_hat - c_k) / (p_K - c_k)
    /// as complex numbers. An instrument pivots about its entry port, so the candidate nearest its
    /// port moves its whole shaft rigidly, where a translation by a fraction of the tip's
    /// displacement bends it; every candidate carries the tip exactly. The P candidates lie evenly
    /// on a circle of 0.7 image sides' radius about the centre, outside the endoscope's field of
    /// view. 0 (the default) adds none. Not with `warp_layers`.
    pub pivot_layers: usize,
    /// With `motion_layers` or `pivot_layers`: the per-pixel softmax over the layers divides its
    /// logits by this temperature. 1 (the default) is the softmax the composer was trained with; below
    /// 1 each pixel leans harder on its most likely layer, so an instrument the blend spreads over
    /// several shifted copies is drawn more opaque in one place (0 would be `hard_layers`' arg max).
    /// A serving-time knob: a bundle's composer can be sharpened without retraining. Must be finite
    /// and above 0.
    pub layer_temperature: f64,
    /// With `motion_layers` and `pivot_layers`: the last future step (1-based) whose frame may use
    /// the motion layers; later frames are composed from the decoded forecast, the unmoved last frame
    /// and the pivot layers only. A softmax over translations by neighbouring fractions of a large
    /// tip displacement hedges between them and draws the instrument as several faded copies; a pivot
    /// layer moves the whole shaft rigidly. Early, where the displacement is a few pixels, the
    /// fractions draw the small motions the pivots miss. 0 (the default): every step may use them.
    #[serde(skip_serializing_if = "is_zero")]
    pub motion_layers_until: usize,
    /// With `pivot_layers`: each frame's pivot weight goes to one candidate, the one whose weight
    /// summed over the frame is the largest, which takes per pixel the sum of all the pivot layers'
    /// weights. The forecast moves one instrument, which has one port; a softmax spread over
    /// neighbouring candidates draws its shaft as a fan of faint turned copies. A serving-time
    /// switch (the arg max passes no gradient to the choice); false (the default) blends them all.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub single_pivot: bool,
    /// With `single_pivot`: the opacity threshold a of the chosen pivot layer. Its weight P(x) becomes
    /// min(1, P(x) / a) per pixel and the other layers share the rest in their trained proportions,
    /// so an instrument the composer drew at weight a or more is drawn opaque and a fainter one
    /// 1 / a times as strong. The composer hedges between "the instrument moved" and "the
    /// instrument where it was", which draws even one turned copy translucent; this commits to the
    /// move without the dither of a per-pixel arg max. A serving-time knob in (0, 1]; 1 (the
    /// default) leaves the weights as trained.
    #[serde(skip_serializing_if = "is_one")]
    pub pivot_opacity: f64,
    /// The tracked instrument drawn once, opaque, where the forecast puts its tip
    /// (`model::instrument`): the grey region that holds the last observed tip in the last frame is
    /// turned and scaled about its port (where it leaves the field of view) so that its tip lands on
    /// each forecast point, and laid over the composed frame. The layers' softmax hedges between
    /// "moved" and "stayed" and draws an uncertain instrument as a translucent ghost near its last
    /// place; this commits to the forecast. A serving-time switch (no weights, not trained with);
    /// false (the default) leaves the composer's frames as they are.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub tracked_instrument: bool,
}

fn is_one(v: &f64) -> bool {
    *v == 1.0
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

impl Default for ComposerConfig {
    fn default() -> Self {
        Self {
            hidden_size: 96,
            num_layers: 1,
            num_heads: 2,
            mlp_hidden_size: 384,
            moves_tool: true,
            pixel_hidden: 0,
            step_embedding: true,
            motion_layers: 0,
            hard_layers: false,
            warp_layers: false,
            pivot_layers: 0,
            layer_temperature: 1.0,
            motion_layers_until: 0,
            single_pivot: false,
            pivot_opacity: 1.0,
            tracked_instrument: false,
        }
    }
}

/// How a forecast's latents become frames (`DecoderConfig::composition`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameComposition {
    /// The paper: frame_{K+j} = D(Z_hat_{K+j}).
    #[default]
    Direct,
    /// frame_{K+j} = x_K + D(Z_hat_{K+j}) - D(Z_K): the decoded change since the last observed
    /// frame, added to that frame. Where the forecast keeps the latent, the frame stays the sharp
    /// observed one, so the decoder's reconstruction error no longer caps still regions.
    LastFrameResidual,
    /// Beyond the paper: the learned composer (`model::composer`) keeps the last observed frame
    /// where the forecast says nothing changes, moves its instrument with the forecast tip, and
    /// takes the decoded frame elsewhere. Needs `composer.safetensors` in the bundle.
    Composer,
}

impl FrameComposition {
    pub(crate) fn as_str(self) -> &'static str {
        match self {
            FrameComposition::Direct => "direct",
            FrameComposition::LastFrameResidual => "last_frame_residual",
            FrameComposition::Composer => "composer",
        }
    }
}

impl std::str::FromStr for FrameComposition {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "direct" => Ok(FrameComposition::Direct),
            "last_frame_residual" => Ok(FrameComposition::LastFrameResidual),
            "composer" => Ok(FrameComposition::Composer),
            other => anyhow::bail!("unknown frame composition {other:?} (direct, last_frame_residual or composer)"),
        }
    }
}

/// The rollout protocol. Defaults are the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutConfig {
    /// K, the number of history steps.
    pub history: usize,
    /// c, the steps predicted per chunk.
    pub chunk: usize,
    /// H, the maximum forecast horizon.
    pub(crate) horizon: usize,
    /// Beyond the paper: how many chunked rollouts are averaged into the forecast, an odd number.
    /// Member 0 rolls out from the history as given, the others in pairs with opposite Gaussian noise
    /// of `ensemble_point_noise` on their points (member 2q - 1 gets e, member 2q gets -e); each
    /// member feeds back its own predictions, and each chunk's forecast is the members' mean
    /// (`ensemble_mean`). 1 (the default, and what bundles made before this field existed hold) is
    /// the paper's single rollout. A one-shot prediction averages its members' forwards the same
    /// way when the noise is on the history, and is the single forward when it is on the feedback.
    #[serde(default = "default_ensemble")]
    pub(crate) ensemble: usize,
    /// Standard deviation of the ensemble's point noise, as a fraction of the frame's width
    /// (x) and height (y), independently per history step and coordinate.
    #[serde(default)]
    pub(crate) ensemble_point_noise: f32,
    /// Where the ensemble's noise goes: `history` (the default) perturbs each member's observed
    /// points once; `feedback` leaves the history alone and perturbs the points each member feeds
    /// back after every chunk, so the first chunk is the single rollout's and the members differ as
    /// the fed-back points' own errors would make them.
    #[serde(default)]
    pub(crate) ensemble_noise_at: EnsembleNoise,
    /// What the ensemble averages: `all` (the default) the latents and the points; `points` the
    /// points only, the latents (and so the decoded frames) being member 0's, the rollout without
    /// noise, which averaging cannot blur.
    #[serde(default)]
    pub(crate) ensemble_mean: EnsembleMean,
    /// Seed of the ensemble's noise. The noise depends on the seed, the member, the step and the
    /// coordinate only (not on the clip or its place in a batch), so a forecast is a function of its
    /// input alone.
    #[serde(default)]
    pub(crate) ensemble_seed: u64,
}

fn default_ensemble() -> usize {
    1
}

impl RolloutConfig {
    /// The horizon rule, the one the library, the service and the offline forecast all apply: a
    /// positive multiple of the chunk, at most the configured maximum.
    pub(crate) fn check_horizon(&self, horizon: usize) -> Result<(), String> {
        if horizon == 0 || !horizon.is_multiple_of(self.chunk) || horizon > self.horizon {
            return Err(format!(
                "horizon must be a multiple of {} from {} to {}, got {horizon}",
                self.chunk, self.chunk, self.horizon
            ));
        }
        Ok(())
    }
}

impl Default for RolloutConfig {
    fn default() -> Self {
        Self {
            history: 5,
            chunk: 3,
            horizon: 15,
            ensemble: 1,
            ensemble_point_noise: 0.0,
            ensemble_noise_at: EnsembleNoise::History,
            ensemble_mean: EnsembleMean::All,
            ensemble_seed: 0,
        }
    }
}

/// A whole model: encoder, predictor, decoder and rollout; a bundle's `config.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Name of the preset the config started from.
    pub preset: String,
    /// The frozen encoder.
    pub encoder: EncoderConfig,
    /// Which frames each history step's encoding sees.
    pub causal_rule: CausalRule,
    /// The joint predictor.
    pub predictor: PredictorConfig,
    /// The frozen decoder.
    pub decoder: DecoderConfig,
    /// History, chunk and horizon (the paper's K, c and H).
    #[serde(default)]
    pub rollout: RolloutConfig,
}

pub(crate) const PRESETS: [&str; 2] = ["tiny", "surgmotion-vitl"];

const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

impl ModelConfig {
    /// A named preset (`tiny` or `surgmotion-vitl`).
    pub fn preset(name: &str) -> anyhow::Result<Self> {
        match name {
            "tiny" => Ok(Self::tiny()),
            "surgmotion-vitl" => Ok(Self::surgmotion_vitl()),
            _ => anyhow::bail!("unknown preset '{name}'; known presets: {}", PRESETS.join(", ")),
        }
    }

    /// CPU-sized model, trainable end to end on two cores. Head dim 64 as in ViT-L, so the RoPE
    /// layout (3 x 20 rotated dims, 4 left alone) is the pretrained one.
    pub fn tiny() -> Self {
        Self {
            preset: "tiny".into(),
            encoder: EncoderConfig {
                image_size: 128,
                patch_size: 16,
                tubelet_size: 2,
                in_channels: 3,
                hidden_size: 192,
                num_layers: 4,
                num_heads: 3,
                mlp_hidden_size: 768,
                qkv_bias: true,
                layer_norm_eps: 1e-6,
                rope_theta: 10_000.0,
                mid_layer: 1,
                image_mean: IMAGENET_MEAN,
                image_std: IMAGENET_STD,
            },
            causal_rule: CausalRule::PreviousAndCurrent,
            // Narrower than the encoder: a chunked training step runs the predictor five times with
            // backward, and this width keeps the whole recipe within the 2-core budget.
            predictor: PredictorConfig {
                hidden_size: 128,
                num_layers: 2,
                num_heads: 2,
                mlp_hidden_size: 512,
                traj_embed_hidden: 64,
                visual_head_layers: 1,
                traj_head_hidden: 256,
                traj_velocity_scale: 20.0,
                traj_head_features: PointFeatures::Scaled,
                traj_head_pool: TrajPool::Mean,
                visual_head_action: VisualAction::None,
                visual_residual_base: VisualBase::Latest,
                traj_residual_base: TrajBase::Chained,
                depth_embedding: false,
                observed_context: false,
                traj_prior: TrajPrior::ConstantVelocity,
                traj_prior_k: default_traj_prior_k(),
                traj_prior_y_scale: default_traj_prior_y_scale(),
                layer_norm_eps: 1e-6,
                head_init_std: 2e-3,
            },
            // Three blocks and overlapping patches (4 px each side): disjoint patches from two
            // blocks capped reconstruction at about 30.7 dB with visible 16 px seams.
            decoder: DecoderConfig {
                hidden_size: 192,
                num_layers: 3,
                num_heads: 3,
                mlp_hidden_size: 768,
                layer_norm_eps: 1e-6,
                patch_overlap: 4,
                composition: FrameComposition::Direct,
                composition_deadband: 0.0,
                composer: ComposerConfig::default(),
            },
            rollout: RolloutConfig::default(),
        }
    }

    /// The paper's encoder: SurgMotion ViT-L/16, tubelet 2, 256 x 256.
    pub fn surgmotion_vitl() -> Self {
        Self {
            preset: "surgmotion-vitl".into(),
            encoder: EncoderConfig {
                image_size: 256,
                patch_size: 16,
                tubelet_size: 2,
                in_channels: 3,
                hidden_size: 1024,
                num_layers: 24,
                num_heads: 16,
                mlp_hidden_size: 4096,
                qkv_bias: true,
                layer_norm_eps: 1e-6,
                rope_theta: 10_000.0,
                // Middle of the 24 blocks (the 12th); vjepa2's probes also tap 5/11/17/23.
                mid_layer: 11,
                image_mean: IMAGENET_MEAN,
                image_std: IMAGENET_STD,
            },
            causal_rule: CausalRule::PreviousAndCurrent,
            predictor: PredictorConfig {
                hidden_size: 512,
                num_layers: 4,
                num_heads: 8,
                mlp_hidden_size: 2048,
                traj_embed_hidden: 128,
                visual_head_layers: 1,
                traj_head_hidden: 512,
                traj_velocity_scale: 20.0,
                traj_head_features: PointFeatures::Scaled,
                traj_head_pool: TrajPool::Mean,
                visual_head_action: VisualAction::None,
                visual_residual_base: VisualBase::Latest,
                traj_residual_base: TrajBase::Chained,
                depth_embedding: false,
                observed_context: false,
                traj_prior: TrajPrior::ConstantVelocity,
                traj_prior_k: default_traj_prior_k(),
                traj_prior_y_scale: default_traj_prior_y_scale(),
                layer_norm_eps: 1e-6,
                head_init_std: 2e-3,
            },
            decoder: DecoderConfig {
                hidden_size: 512,
                num_layers: 4,
                num_heads: 8,
                mlp_hidden_size: 2048,
                layer_norm_eps: 1e-6,
                patch_overlap: 4,
                composition: FrameComposition::Direct,
                composition_deadband: 0.0,
                composer: ComposerConfig::default(),
            },
            rollout: RolloutConfig::default(),
        }
    }

    /// Parses and validates a complete TOML model config, the format [`Self::to_toml_string`] writes
    /// (a bundle's `config.toml`). Only fields marked `#[serde(default)]` may be left out; a preset
    /// name does not fill in the rest.
    pub fn from_toml_str(text: &str) -> anyhow::Result<Self> {
        let cfg: Self = toml::from_str(text)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The config as TOML, the format [`Self::from_toml_str`] reads.
    pub fn to_toml_string(&self) -> anyhow::Result<String> {
        Ok(toml::to_string_pretty(self)?)
    }

    pub(crate) fn validate(&self) -> anyhow::Result<()> {
        let e = &self.encoder;
        let p = &self.predictor;
        let d = &self.decoder;
        let r = &self.rollout;
        let mut problems = Vec::new();
        if e.patch_size == 0 || !e.image_size.is_multiple_of(e.patch_size) {
            problems.push(format!(
                "encoder.image_size {} is not a multiple of encoder.patch_size {}",
                e.image_size, e.patch_size
            ));
        }
        for (name, width, heads) in [
            ("encoder", e.hidden_size, e.num_heads),
            ("predictor", p.hidden_size, p.num_heads),
            ("decoder", d.hidden_size, d.num_heads),
            ("decoder.composer", d.composer.hidden_size, d.composer.num_heads),
        ] {
            if heads == 0 || width % heads != 0 {
                problems.push(format!(
                    "{name}.hidden_size {width} is not a multiple of {name}.num_heads {heads}"
                ));
            }
        }
        if !e.head_dim().is_multiple_of(2) {
            problems.push(format!("encoder head dim {} must be even for RoPE", e.head_dim()));
        }
        if e.mid_layer >= e.num_layers {
            problems.push(format!(
                "encoder.mid_layer {} must be below encoder.num_layers {}",
                e.mid_layer, e.num_layers
            ));
        }
        if self.causal_rule == CausalRule::PreviousAndCurrent && e.tubelet_size != 2 {
            problems.push("causal_rule previous_and_current needs encoder.tubelet_size 2".to_string());
        }
        if !(d.composition_deadband.is_finite() && d.composition_deadband >= 0.0) {
            problems.push(format!(
                "decoder.composition_deadband {} must be a finite number >= 0",
                d.composition_deadband
            ));
        }
        if 2 * d.patch_overlap > e.patch_size {
            problems.push(format!(
                "decoder.patch_overlap {} must be at most half of encoder.patch_size {}",
                d.patch_overlap, e.patch_size
            ));
        }
        if p.traj_prior_k == 0 {
            problems.push("predictor.traj_prior_k must be at least 1".into());
        }
        if !(p.traj_prior_y_scale.is_finite() && p.traj_prior_y_scale > 0.0) {
            problems.push(format!(
                "predictor.traj_prior_y_scale must be a positive number, got {}",
                p.traj_prior_y_scale
            ));
        }
        if r.history < 2 {
            problems.push("rollout.history must be at least 2 (the velocity needs two points)".into());
        }
        if r.chunk == 0 || r.chunk > r.history {
            problems.push(format!(
                "rollout.chunk {} must be in 1..=history ({})",
                r.chunk, r.history
            ));
        }
        if r.horizon == 0 || !r.horizon.is_multiple_of(r.chunk) {
            problems.push(format!(
                "rollout.horizon {} must be a positive multiple of rollout.chunk {}",
                r.horizon, r.chunk
            ));
        }
        if r.ensemble.is_multiple_of(2) {
            problems.push(format!(
                "rollout.ensemble {} must be odd: 1 (a single rollout), or the rollout without noise and pairs \
                 of members with opposite noise",
                r.ensemble
            ));
        }
        if !(r.ensemble_point_noise.is_finite() && r.ensemble_point_noise >= 0.0) {
            problems.push(format!(
                "rollout.ensemble_point_noise {} must be a finite number >= 0",
                r.ensemble_point_noise
            ));
        }
        if problems.is_empty() {
            Ok(())
        } else {
            anyhow::bail!("invalid model config:\n  - {}", problems.join("\n  - "))
        }
    }
}

/// Chunked rollout (the paper's main setting) or direct one-shot prediction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutMode {
    /// Chunks of `rollout.chunk` steps, each predicted from the last history window.
    Chunked,
    /// All `rollout.horizon` steps in one forward pass.
    Oneshot,
}

impl RolloutMode {
    /// Future-step embeddings (and predicted steps) per forward pass.
    pub(crate) fn steps_per_forward(self, rollout: &RolloutConfig) -> usize {
        match self {
            RolloutMode::Chunked => rollout.chunk,
            RolloutMode::Oneshot => rollout.horizon,
        }
    }

    /// The name used in file names, configs and requests (`chunked`, `oneshot`).
    pub fn as_str(self) -> &'static str {
        match self {
            RolloutMode::Chunked => "chunked",
            RolloutMode::Oneshot => "oneshot",
        }
    }
}

impl std::str::FromStr for RolloutMode {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "chunked" => Ok(Self::Chunked),
            "oneshot" | "one-shot" | "one_shot" => Ok(Self::Oneshot),
            _ => anyhow::bail!("unknown mode '{s}': expected 'chunked' or 'oneshot'"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_round_trip_through_toml() {
        for name in PRESETS {
            let cfg = ModelConfig::preset(name).unwrap();
            cfg.validate().unwrap();
            let back = ModelConfig::from_toml_str(&cfg.to_toml_string().unwrap()).unwrap();
            assert_eq!(cfg, back);
        }
    }

    #[test]
    fn the_priors_vertical_weight_is_written_only_when_set() {
        // Bundles made before the field existed (the shipped one among them) keep their text.
        let text = ModelConfig::tiny().to_toml_string().unwrap();
        assert!(!text.contains("traj_prior_y_scale"), "{text}");
        let mut cfg = ModelConfig::tiny();
        cfg.predictor.traj_prior_y_scale = 0.5625;
        let back = ModelConfig::from_toml_str(&cfg.to_toml_string().unwrap()).unwrap();
        assert_eq!(back.predictor.traj_prior_y_scale, 0.5625);
    }

    #[test]
    fn paper_rollout_defaults() {
        let r = RolloutConfig::default();
        assert_eq!((r.history, r.chunk, r.horizon), (5, 3, 15));
        assert_eq!(r.ensemble, 1, "the paper rolls out once");
        assert_eq!(RolloutMode::Chunked.steps_per_forward(&r), 3);
        assert_eq!(RolloutMode::Oneshot.steps_per_forward(&r), 15);
    }

    #[test]
    fn invalid_config_lists_every_problem() {
        let mut cfg = ModelConfig::tiny();
        cfg.encoder.mid_layer = 9;
        cfg.rollout.horizon = 14;
        cfg.rollout.ensemble = 0;
        cfg.rollout.ensemble_point_noise = f32::NAN;
        cfg.predictor.traj_prior_y_scale = 0.0;
        let err = cfg.validate().unwrap_err().to_string();
        assert!(
            err.contains("traj_prior_y_scale must be a positive number, got 0"),
            "{err}"
        );
        assert!(err.contains("mid_layer"), "{err}");
        assert!(err.contains("horizon"), "{err}");
        assert!(err.contains("rollout.ensemble 0 must be odd"), "{err}");
        assert!(err.contains("ensemble_point_noise NaN"), "{err}");
    }

    #[test]
    fn a_config_without_the_ensemble_fields_is_a_single_rollout() {
        let mut text = ModelConfig::tiny().to_toml_string().unwrap();
        for field in [
            "ensemble = 1\n",
            "ensemble_point_noise = 0.0\n",
            "ensemble_noise_at = \"history\"\n",
            "ensemble_mean = \"all\"\n",
            "ensemble_seed = 0\n",
        ] {
            assert!(text.contains(field), "{field} not written");
            text = text.replace(field, "");
        }
        assert_eq!(ModelConfig::from_toml_str(&text).unwrap(), ModelConfig::tiny());
    }
}
