//! Model input: a dense, masked batch of scenes.
//!
//! The model serves many scenes per forward call (one GPU launch sequence for a whole
//! frame of the live pipeline, or a whole training mini-batch), so scenes of different
//! sizes are padded to the largest one and a mask says which agent slots are real.
//! [`HostBatch`] is the plain-`Vec` form that readers, the IPC layer and the baselines
//! fill; [`SceneBatch`] is its validated device copy.

use burn::tensor::{Int, Tensor, TensorData, backend::Backend};

use kigan_data::AgentClass;

use super::config::PHASE_COUNT;

/// Why a batch was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BatchError {
    /// A batch needs at least one scene and one agent slot.
    #[error("empty batch: {0} is zero")]
    Empty(&'static str),
    /// Displacements need two observed frames.
    #[error("obs_len must be at least 2 (got {0})")]
    ObsTooShort(usize),
    /// A buffer does not match the declared dimensions.
    #[error("{field} has {got} elements, the dimensions need {expected}")]
    Length {
        /// Which buffer.
        field: &'static str,
        /// `B·A·T·…` from the dimensions.
        expected: usize,
        /// What the buffer holds.
        got: usize,
    },
    /// NaN or ±inf in a float buffer.
    #[error("{field}[{index}] is not finite ({value})")]
    NonFinite {
        /// Which buffer.
        field: &'static str,
        /// Flat index into it.
        index: usize,
        /// The offending value.
        value: f32,
    },
    /// Class code outside `0..AgentClass::COUNT`.
    #[error(
        "scene {scene} agent {agent}: class code {code} is not in 0..{}",
        AgentClass::COUNT
    )]
    ClassOutOfRange {
        /// Scene index.
        scene: usize,
        /// Agent slot.
        agent: usize,
        /// The code.
        code: i64,
    },
    /// Phase code outside `0..6`.
    #[error("scene {scene} frame {frame}: phase code {code} is not in 0..{PHASE_COUNT}")]
    PhaseOutOfRange {
        /// Scene index.
        scene: usize,
        /// Observed frame.
        frame: usize,
        /// The code.
        code: i64,
    },
    /// Mask entries must be exactly 0 or 1.
    #[error("scene {scene} agent {agent}: mask value {value} is neither 0 nor 1")]
    BadMask {
        /// Scene index.
        scene: usize,
        /// Agent slot.
        agent: usize,
        /// The value.
        value: f32,
    },
    /// A per-agent track in [`HostBatch::from_scenes`] has the wrong length.
    #[error("scene {scene} agent {agent}: {field} has {got} frames, expected {expected}")]
    TrackLength {
        /// Scene index.
        scene: usize,
        /// Agent index within the scene.
        agent: usize,
        /// Which series.
        field: &'static str,
        /// `obs_len`.
        expected: usize,
        /// What it had.
        got: usize,
    },
}

/// Host-side batch of `B` scenes × `A` agent slots × `T` observed frames.
///
/// Every buffer is dense, row-major (C order), last index fastest:
///
/// | field        | shape        | content                                                   |
/// |--------------|--------------|-----------------------------------------------------------|
/// | `obs_xy`     | `[B,A,T,2]`  | absolute x, y in metres                                   |
/// | `obs_motion` | `[B,A,T,4]`  | vx, vy (m/s), ax, ay (m/s²)                               |
/// | `class`      | `[B,A]`      | [`AgentClass`] code 0..7                                  |
/// | `size`       | `[B,A,2]`    | length, width in metres                                   |
/// | `phase`      | `[B,T]`      | signal-phase code 0..=5 per observed frame                |
/// | `mask`       | `[B,A]`      | 1 = real agent, 0 = padding slot                          |
///
/// Padding slots may sit anywhere (not only at the end); their content is ignored by
/// the model but must still be finite and in range (zeros are the convention).
#[derive(Debug, Clone, PartialEq)]
pub struct HostBatch {
    /// `B`.
    pub scenes: usize,
    /// `A` (agent slots per scene, padded).
    pub agents: usize,
    /// `T`.
    pub obs_len: usize,
    /// `[B,A,T,2]`.
    pub obs_xy: Vec<f32>,
    /// `[B,A,T,4]`.
    pub obs_motion: Vec<f32>,
    /// `[B,A]`.
    pub class: Vec<i64>,
    /// `[B,A,2]`.
    pub size: Vec<f32>,
    /// `[B,T]`.
    pub phase: Vec<i64>,
    /// `[B,A]`.
    pub mask: Vec<f32>,
    /// `[B]`: the noise key of each scene (see [`HostScene::key`]).
    pub noise_keys: Vec<u64>,
}

/// One agent's observed track, for [`HostBatch::from_scenes`].
#[derive(Debug, Clone, PartialEq)]
pub struct AgentTrack {
    /// `T` absolute positions (m).
    pub xy: Vec<[f32; 2]>,
    /// `T` × (vx, vy, ax, ay).
    pub motion: Vec<[f32; 4]>,
    /// Road-user class.
    pub class: AgentClass,
    /// Length, width (m).
    pub size: [f32; 2],
}

impl AgentTrack {
    /// From observed `[x, y, vx, vy, ax, ay]` rows, oldest first: the one conversion of
    /// both the offline windows ([`kigan_data::SceneWindow`]) and the live payloads.
    pub fn from_obs(obs: &[[f32; 6]], class: AgentClass, length: f32, width: f32) -> AgentTrack {
        AgentTrack {
            xy: obs.iter().map(|o| [o[0], o[1]]).collect(),
            motion: obs.iter().map(|o| [o[2], o[3], o[4], o[5]]).collect(),
            class,
            size: [length, width],
        }
    }
}

/// One scene (all agents of one observation window), for [`HostBatch::from_scenes`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HostScene {
    /// Identifies the scene for the model's noise: with the predictor's seed it fixes
    /// the samples of this scene whatever batch it is served in (offline evaluation and
    /// the live pipeline use the anchor frame and part, so their samples agree).
    pub key: u64,
    /// `T` phase codes (0..=5).
    pub phase: Vec<u8>,
    /// The real agents of the scene.
    pub agents: Vec<AgentTrack>,
}

/// The [`HostScene::key`] of an observation window: its anchor frame and part. Offline
/// evaluation and the live pipeline both use it, so the model draws the same noise for
/// the same window in both.
pub fn scene_key(anchor_frame: u32, part: u16) -> u64 {
    (u64::from(part) << 32) | u64::from(anchor_frame)
}

impl HostBatch {
    /// A batch of the given size with every buffer zeroed and every slot padding.
    pub fn zeroed(scenes: usize, agents: usize, obs_len: usize) -> Self {
        let ba = scenes * agents;
        Self {
            scenes,
            agents,
            obs_len,
            obs_xy: vec![0.0; ba * obs_len * 2],
            obs_motion: vec![0.0; ba * obs_len * 4],
            class: vec![0; ba],
            size: vec![0.0; ba * 2],
            phase: vec![0; scenes * obs_len],
            mask: vec![0.0; ba],
            noise_keys: vec![0; scenes],
        }
    }

    /// Packs scenes into one batch padded to the largest scene (at least one slot).
    pub fn from_scenes(scenes: &[HostScene], obs_len: usize) -> Result<Self, BatchError> {
        Self::from_scenes_padded(scenes, obs_len, 0, 1)
    }

    /// [`HostBatch::from_scenes`] with at least `min_scenes` scenes and `min_agents`
    /// agent slots: the extra scenes are empty (no agents, phase 0) and the extra
    /// slots padding. Forecasts of the real agents do not change (the model is
    /// padding-invariant and the noise is keyed), so a GPU server can keep to a few
    /// tensor shapes and compile its kernels for them once.
    pub fn from_scenes_padded(
        scenes: &[HostScene],
        obs_len: usize,
        min_scenes: usize,
        min_agents: usize,
    ) -> Result<Self, BatchError> {
        let agents = scenes
            .iter()
            .map(|s| s.agents.len())
            .max()
            .unwrap_or(0)
            .max(min_agents)
            .max(1);
        let mut out = Self::zeroed(scenes.len().max(min_scenes), agents, obs_len);
        for (b, scene) in scenes.iter().enumerate() {
            if scene.phase.len() != obs_len {
                return Err(BatchError::TrackLength {
                    scene: b,
                    agent: 0,
                    field: "phase",
                    expected: obs_len,
                    got: scene.phase.len(),
                });
            }
            for (t, &p) in scene.phase.iter().enumerate() {
                out.phase[b * obs_len + t] = i64::from(p);
            }
            out.noise_keys[b] = scene.key;
            for (a, track) in scene.agents.iter().enumerate() {
                let check = |field, got| {
                    if got == obs_len {
                        Ok(())
                    } else {
                        Err(BatchError::TrackLength {
                            scene: b,
                            agent: a,
                            field,
                            expected: obs_len,
                            got,
                        })
                    }
                };
                check("xy", track.xy.len())?;
                check("motion", track.motion.len())?;
                let slot = b * agents + a;
                for t in 0..obs_len {
                    let i = slot * obs_len + t;
                    out.obs_xy[i * 2..i * 2 + 2].copy_from_slice(&track.xy[t]);
                    out.obs_motion[i * 4..i * 4 + 4].copy_from_slice(&track.motion[t]);
                }
                out.class[slot] = i64::from(track.class.code());
                out.size[slot * 2..slot * 2 + 2].copy_from_slice(&track.size);
                out.mask[slot] = 1.0;
            }
        }
        out.validate()?;
        Ok(out)
    }

    /// Checks dimensions, finiteness and code ranges; see [`BatchError`].
    pub fn validate(&self) -> Result<(), BatchError> {
        if self.scenes == 0 {
            return Err(BatchError::Empty("scenes"));
        }
        if self.agents == 0 {
            return Err(BatchError::Empty("agents"));
        }
        if self.obs_len < 2 {
            return Err(BatchError::ObsTooShort(self.obs_len));
        }
        let (b, a, t) = (self.scenes, self.agents, self.obs_len);
        let lengths = [
            ("obs_xy", b * a * t * 2, self.obs_xy.len()),
            ("obs_motion", b * a * t * 4, self.obs_motion.len()),
            ("class", b * a, self.class.len()),
            ("size", b * a * 2, self.size.len()),
            ("phase", b * t, self.phase.len()),
            ("mask", b * a, self.mask.len()),
            ("noise_keys", b, self.noise_keys.len()),
        ];
        for (field, expected, got) in lengths {
            if expected != got {
                return Err(BatchError::Length {
                    field,
                    expected,
                    got,
                });
            }
        }
        for (field, buf) in [
            ("obs_xy", &self.obs_xy),
            ("obs_motion", &self.obs_motion),
            ("size", &self.size),
            ("mask", &self.mask),
        ] {
            if let Some((index, &value)) = buf.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(BatchError::NonFinite {
                    field,
                    index,
                    value,
                });
            }
        }
        for (i, &code) in self.class.iter().enumerate() {
            if !(0..AgentClass::COUNT as i64).contains(&code) {
                return Err(BatchError::ClassOutOfRange {
                    scene: i / a,
                    agent: i % a,
                    code,
                });
            }
        }
        for (i, &code) in self.phase.iter().enumerate() {
            if !(0..PHASE_COUNT as i64).contains(&code) {
                return Err(BatchError::PhaseOutOfRange {
                    scene: i / t,
                    frame: i % t,
                    code,
                });
            }
        }
        for (i, &value) in self.mask.iter().enumerate() {
            if value != 0.0 && value != 1.0 {
                return Err(BatchError::BadMask {
                    scene: i / a,
                    agent: i % a,
                    value,
                });
            }
        }
        Ok(())
    }

    /// Number of real (unmasked) agents over all scenes.
    pub fn valid_agents(&self) -> usize {
        self.mask.iter().filter(|&&m| m == 1.0).count()
    }

    /// Last observed position of slot `(b, a)`.
    ///
    /// # Panics
    /// If `b ≥ scenes`, `a ≥ agents` or the buffers are shorter than the dimensions
    /// (call [`HostBatch::validate`] first).
    pub fn last_xy(&self, b: usize, a: usize) -> [f32; 2] {
        let i = ((b * self.agents + a) * self.obs_len + self.obs_len - 1) * 2;
        [self.obs_xy[i], self.obs_xy[i + 1]]
    }

    /// Last observed (vx, vy, ax, ay) of slot `(b, a)`.
    ///
    /// # Panics
    /// As [`HostBatch::last_xy`].
    pub fn last_motion(&self, b: usize, a: usize) -> [f32; 4] {
        let i = ((b * self.agents + a) * self.obs_len + self.obs_len - 1) * 4;
        [
            self.obs_motion[i],
            self.obs_motion[i + 1],
            self.obs_motion[i + 2],
            self.obs_motion[i + 3],
        ]
    }

    /// A copy with the agent slots rearranged: slot `a` of the result is slot
    /// `order[a]` of `self`, or a zeroed padding slot where `order[a]` is `None`.
    /// Lets callers pad (append `None`s) or permute scenes without touching layouts.
    pub fn remap_agents(&self, order: &[Option<usize>]) -> Result<Self, BatchError> {
        if let Some(&Some(bad)) = order
            .iter()
            .find(|o| matches!(o, Some(i) if *i >= self.agents))
        {
            return Err(BatchError::Length {
                field: "agent order",
                expected: self.agents,
                got: bad + 1,
            });
        }
        let (t, a_new) = (self.obs_len, order.len());
        let mut out = Self::zeroed(self.scenes, a_new, t);
        out.phase.clone_from(&self.phase);
        out.noise_keys.clone_from(&self.noise_keys);
        for b in 0..self.scenes {
            for (a, src) in order.iter().enumerate() {
                let Some(src) = *src else { continue };
                let (d, s) = (b * a_new + a, b * self.agents + src);
                out.obs_xy[d * t * 2..(d + 1) * t * 2]
                    .copy_from_slice(&self.obs_xy[s * t * 2..(s + 1) * t * 2]);
                out.obs_motion[d * t * 4..(d + 1) * t * 4]
                    .copy_from_slice(&self.obs_motion[s * t * 4..(s + 1) * t * 4]);
                out.class[d] = self.class[s];
                out.size[d * 2..d * 2 + 2].copy_from_slice(&self.size[s * 2..s * 2 + 2]);
                out.mask[d] = self.mask[s];
            }
        }
        Ok(out)
    }
}

/// Device-side, validated copy of a [`HostBatch`].
///
/// Shapes: `obs_xy [B,A,T,2]`, `obs_motion [B,A,T,4]`, `class [B,A]` (Int),
/// `size [B,A,2]`, `phase [B,T]` (Int), `mask [B,A]` (float 1/0).
#[derive(Debug, Clone)]
pub struct SceneBatch<B: Backend> {
    /// `[B,A,T,2]` absolute positions (m).
    pub obs_xy: Tensor<B, 4>,
    /// `[B,A,T,4]` vx, vy, ax, ay.
    pub obs_motion: Tensor<B, 4>,
    /// `[B,A]` class codes.
    pub class: Tensor<B, 2, Int>,
    /// `[B,A,2]` length, width (m).
    pub size: Tensor<B, 3>,
    /// `[B,T]` phase codes.
    pub phase: Tensor<B, 2, Int>,
    /// `[B,A]` 1 = real agent, 0 = padding.
    pub mask: Tensor<B, 2>,
}

impl<B: Backend> SceneBatch<B> {
    /// Validates `host` and uploads it to `device`.
    pub fn from_host(host: &HostBatch, device: &B::Device) -> Result<Self, BatchError> {
        host.validate()?;
        let (b, a, t) = (host.scenes, host.agents, host.obs_len);
        Ok(Self {
            obs_xy: Tensor::from_data(TensorData::new(host.obs_xy.clone(), [b, a, t, 2]), device),
            obs_motion: Tensor::from_data(
                TensorData::new(host.obs_motion.clone(), [b, a, t, 4]),
                device,
            ),
            class: Tensor::from_data(TensorData::new(host.class.clone(), [b, a]), device),
            size: Tensor::from_data(TensorData::new(host.size.clone(), [b, a, 2]), device),
            phase: Tensor::from_data(TensorData::new(host.phase.clone(), [b, t]), device),
            mask: Tensor::from_data(TensorData::new(host.mask.clone(), [b, a]), device),
        })
    }

    /// `(B, A, T)`.
    pub fn dims(&self) -> (usize, usize, usize) {
        let [b, a, t, _] = self.obs_xy.dims();
        (b, a, t)
    }

    /// Last observed positions `[B,A,2]`.
    pub fn last_xy(&self) -> Tensor<B, 3> {
        let (b, a, t) = self.dims();
        self.obs_xy.clone().narrow(2, t - 1, 1).reshape([b, a, 2])
    }

    /// Last observed velocities `[B,A,2]` (vx, vy of `obs_motion`).
    pub fn last_velocity(&self) -> Tensor<B, 3> {
        let (b, a, t) = self.dims();
        self.obs_motion
            .clone()
            .narrow(2, t - 1, 1)
            .narrow(3, 0, 2)
            .reshape([b, a, 2])
    }

    /// Per-step displacements `[B,A,T-1,2]` (`p_t − p_{t−1}`).
    pub fn displacements(&self) -> Tensor<B, 4> {
        let (_, _, t) = self.dims();
        let later = self.obs_xy.clone().narrow(2, 1, t - 1);
        let earlier = self.obs_xy.clone().narrow(2, 0, t - 1);
        later - earlier
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;

    fn one_scene() -> HostScene {
        HostScene {
            key: 0,
            phase: vec![1, 1, 2],
            agents: vec![AgentTrack {
                xy: vec![[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]],
                motion: vec![[10.0, 0.0, 0.0, 0.0]; 3],
                class: AgentClass::Bus,
                size: [12.0, 2.5],
            }],
        }
    }

    #[test]
    fn from_scenes_pads_and_uploads() {
        let two = HostScene {
            agents: vec![one_scene().agents[0].clone(); 2],
            ..one_scene()
        };
        let host = HostBatch::from_scenes(&[one_scene(), two], 3).expect("valid");
        assert_eq!((host.scenes, host.agents, host.obs_len), (2, 2, 3));
        assert_eq!(host.mask, vec![1.0, 0.0, 1.0, 1.0]);
        assert_eq!(host.class[0], 2);
        let dev = Default::default();
        let batch = SceneBatch::<NdArray>::from_host(&host, &dev).expect("uploads");
        assert_eq!(batch.dims(), (2, 2, 3));
        let d: Vec<f32> = batch.displacements().into_data().to_vec().expect("f32");
        assert_eq!(&d[..4], &[1.0, 0.0, 1.0, 0.0]);
        let last: Vec<f32> = batch.last_xy().into_data().to_vec().expect("f32");
        assert_eq!(&last[..2], &[2.0, 0.0]);
    }

    #[test]
    fn validation_rejects_bad_input() {
        let good = HostBatch::from_scenes(&[one_scene()], 3).expect("valid");
        let mut nan = good.clone();
        nan.obs_xy[3] = f32::NAN;
        assert!(matches!(
            nan.validate(),
            Err(BatchError::NonFinite {
                field: "obs_xy",
                index: 3,
                ..
            })
        ));
        let mut inf = good.clone();
        inf.obs_motion[0] = f32::INFINITY;
        assert!(matches!(
            inf.validate(),
            Err(BatchError::NonFinite {
                field: "obs_motion",
                ..
            })
        ));
        let mut class = good.clone();
        class.class[0] = 7;
        assert!(matches!(
            class.validate(),
            Err(BatchError::ClassOutOfRange { code: 7, .. })
        ));
        let mut phase = good.clone();
        phase.phase[2] = 6;
        assert!(matches!(
            phase.validate(),
            Err(BatchError::PhaseOutOfRange {
                frame: 2,
                code: 6,
                ..
            })
        ));
        let mut neg = good.clone();
        neg.phase[0] = -1;
        assert!(neg.validate().is_err());
        let mut mask = good.clone();
        mask.mask[0] = 0.5;
        assert!(matches!(mask.validate(), Err(BatchError::BadMask { .. })));
        let mut short = good.clone();
        short.size.pop();
        assert!(matches!(
            short.validate(),
            Err(BatchError::Length { field: "size", .. })
        ));
        let dev = Default::default();
        assert!(SceneBatch::<NdArray>::from_host(&nan, &dev).is_err());
        assert!(HostBatch::from_scenes(&[one_scene()], 4).is_err());
        assert_eq!(
            HostBatch::zeroed(1, 1, 1).validate(),
            Err(BatchError::ObsTooShort(1))
        );
    }

    #[test]
    fn remap_agents_pads_and_permutes() {
        let two = HostScene {
            agents: vec![one_scene().agents[0].clone(); 2],
            ..one_scene()
        };
        let mut host = HostBatch::from_scenes(&[two], 3).expect("valid");
        host.class[1] = 4;
        let re = host
            .remap_agents(&[Some(1), None, Some(0)])
            .expect("in range");
        assert_eq!(re.agents, 3);
        assert_eq!(re.class, vec![4, 0, 2]);
        assert_eq!(re.mask, vec![1.0, 0.0, 1.0]);
        assert!(re.validate().is_ok());
        assert!(host.remap_agents(&[Some(2)]).is_err());
    }
}
