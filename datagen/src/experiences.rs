//! A seeded generator of BDD-X-shaped experiences with a known latent structure, for demos,
//! tests and benchmarks at any scale.
//!
//! The latent structure, per experience:
//! 1. **Video context.** Experiences come in videos of 4-12 clips. Each video has an 8-d latent
//!    (the place and weather); consecutive clips of a video repeat the previous scenario with
//!    probability 0.5.
//! 2. **Scenario** (action + cause), drawn from [`SCENARIOS`] by weight, e.g. "slowing for a red
//!    light": action predicates `Decelerate, Stop`, cause predicate `SolidRedLight`, a
//!    decelerate-to-stop control profile, and one of a few phrasings of action and justification.
//! 3. **Control** (28 floats, speed/curvature/acceleration/course x 7, course halved like BDD-X):
//!    the scenario's profile with random start speed, rates and noise; `next` continues the trend.
//! 4. **Predicates**: the cause predicate as a detector sees it (recall 0.85, and each other
//!    environment predicate fires falsely with probability 0.01); one HCS velocity and one HCS
//!    direction predicate read off the control profile by thresholds, replaced by a random one of
//!    its group with probability 0.1 (detector noise).
//! 5. **Video** (1024 floats, optional): a fixed random projection of [3 x scenario one-hot,
//!    mean speed / 10, mean curvature, video latent] plus N(0, 4) noise per dimension (signal std about 2: a weak, noisy view),
//!    L2-normalised: a noisy projection of the scene.
//! 6. **Text**: action + " " + lower-cased justification; payload carries the ground truth
//!    (`scenario`, `action_predicates`, `next`, `video_id`, `clip`, `control`).

use rand::{Rng as _, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde_json::{json, Value};

use safeauto_storage::experience::{validate, ExperienceDraft};
use safeauto_storage::{Experience, FieldError, Schema};

use safeauto_storage::schema::scenario_text;

/// The generator's seeded random stream: `rand`'s Xoshiro256++ (a fixed algorithm, so a seed
/// gives the same data on every platform and `rand` version), with the draws the generator uses.
#[derive(Debug, Clone)]
pub struct Rng(Xoshiro256PlusPlus);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(Xoshiro256PlusPlus::seed_from_u64(seed))
    }
    /// Uniform in [0, 1).
    pub fn f64(&mut self) -> f64 {
        self.0.random()
    }
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f64()
    }
    pub fn below(&mut self, n: usize) -> usize {
        self.0.random_range(0..n.max(1))
    }
    pub fn bernoulli(&mut self, p: f64) -> bool {
        self.f64() < p
    }
    /// Standard normal.
    pub fn normal(&mut self) -> f64 {
        StandardNormal.sample(&mut self.0)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Profile {
    Stopped,
    DecelToStop,
    Decelerate,
    Accelerate,
    Keep,
    TurnLeft,
    TurnRight,
    LaneLeft,
    LaneRight,
    Merge,
    PullOver,
}

#[derive(Debug)]
pub struct Scenario {
    pub name: &'static str,
    pub weight: f64,
    pub actions: &'static [&'static str],
    pub action_texts: &'static [&'static str],
    pub justifications: &'static [&'static str],
    pub cause: Option<&'static str>,
    pub profile: Profile,
}

pub const SCENARIOS: &[Scenario] = &[
    Scenario {
        name: "stopped_red_light",
        weight: 8.0,
        actions: &["Stop"],
        action_texts: &[
            "The car is stopped",
            "The car is stopped at the intersection",
            "The car remains stopped",
        ],
        justifications: &[
            "Because the light is red.",
            "because the traffic light is red.",
            "since the signal is red.",
        ],
        cause: Some("SolidRedLight"),
        profile: Profile::Stopped,
    },
    Scenario {
        name: "slowing_red_light",
        weight: 8.0,
        actions: &["Decelerate", "Stop"],
        action_texts: &[
            "The car slows down to a stop",
            "The car comes to a stop",
            "The car brakes to a stop",
        ],
        justifications: &[
            "because the traffic light ahead is red.",
            "because the light turned red.",
            "for the red light at the intersection ahead.",
        ],
        cause: Some("SolidRedLight"),
        profile: Profile::DecelToStop,
    },
    Scenario {
        name: "stop_sign",
        weight: 6.0,
        actions: &["Decelerate", "Stop"],
        action_texts: &["The car slows to a stop", "The car stops"],
        justifications: &[
            "because there is a stop sign at the intersection.",
            "because of the stop sign.",
        ],
        cause: Some("StopSign"),
        profile: Profile::DecelToStop,
    },
    Scenario {
        name: "stopped_in_traffic",
        weight: 10.0,
        actions: &["Stop"],
        action_texts: &[
            "The car is stopped",
            "The car is stopped in traffic",
            "The car stays still",
        ],
        justifications: &[
            "because the cars in front of it are stopped.",
            "because traffic is not moving.",
            "because there is a car stopped ahead.",
        ],
        cause: None,
        profile: Profile::Stopped,
    },
    Scenario {
        name: "slowing_for_traffic",
        weight: 8.0,
        actions: &["Decelerate"],
        action_texts: &[
            "The car slows down",
            "The car decelerates",
            "The car is slowing",
        ],
        justifications: &[
            "because traffic ahead is slowing.",
            "because the car in front is braking.",
            "because there is a car ahead.",
        ],
        cause: None,
        profile: Profile::Decelerate,
    },
    Scenario {
        name: "green_light_go",
        weight: 6.0,
        actions: &["Accelerate"],
        action_texts: &[
            "The car accelerates",
            "The car begins to move forward",
            "The car speeds up",
        ],
        justifications: &[
            "because the light turned green.",
            "because the traffic light is green.",
        ],
        cause: Some("SolidGreenLight"),
        profile: Profile::Accelerate,
    },
    Scenario {
        name: "clear_road",
        weight: 18.0,
        actions: &["Keep"],
        action_texts: &[
            "The car drives forward",
            "The car is driving down the road",
            "The car travels at a steady speed",
        ],
        justifications: &[
            "because the road is clear.",
            "because there are no cars in front of it.",
            "as traffic flows freely.",
        ],
        cause: None,
        profile: Profile::Keep,
    },
    Scenario {
        name: "traffic_moving",
        weight: 6.0,
        actions: &["Accelerate"],
        action_texts: &["The car speeds up", "The car accelerates"],
        justifications: &[
            "because traffic is moving forward.",
            "because the lane ahead is clear.",
        ],
        cause: None,
        profile: Profile::Accelerate,
    },
    Scenario {
        name: "turn_left",
        weight: 5.0,
        actions: &["TurnLeft"],
        action_texts: &["The car turns left", "The car makes a left turn"],
        justifications: &[
            "to follow the road.",
            "because it is turning onto another street.",
        ],
        cause: None,
        profile: Profile::TurnLeft,
    },
    Scenario {
        name: "turn_right",
        weight: 5.0,
        actions: &["TurnRight"],
        action_texts: &["The car turns right", "The car makes a right turn"],
        justifications: &[
            "to follow the road.",
            "because it is turning into a parking lot.",
        ],
        cause: None,
        profile: Profile::TurnRight,
    },
    Scenario {
        name: "lane_change_left",
        weight: 2.0,
        actions: &["ChangeToLeftLane"],
        action_texts: &[
            "The car merges into the left lane",
            "The car changes lanes to the left",
        ],
        justifications: &[
            "to pass a slower car.",
            "because the right lane is blocked.",
        ],
        cause: None,
        profile: Profile::LaneLeft,
    },
    Scenario {
        name: "lane_change_right",
        weight: 2.0,
        actions: &["ChangeToRightLane"],
        action_texts: &[
            "The car switches to the right lane",
            "The car moves into the right lane",
        ],
        justifications: &["to prepare for a right turn.", "to let faster cars pass."],
        cause: None,
        profile: Profile::LaneRight,
    },
    Scenario {
        name: "pedestrians_crossing",
        weight: 3.0,
        actions: &["Decelerate"],
        action_texts: &["The car slows down", "The car slows"],
        justifications: &[
            "because pedestrians are crossing the street.",
            "for a pedestrian in the crosswalk.",
        ],
        cause: Some("PedCrossingSign"),
        profile: Profile::Decelerate,
    },
    Scenario {
        name: "yellow_light",
        weight: 2.0,
        actions: &["Decelerate", "Stop"],
        action_texts: &["The car slows to a stop", "The car brakes"],
        justifications: &[
            "because the light turned yellow.",
            "because the signal is changing to red.",
        ],
        cause: Some("SolidYellowLight"),
        profile: Profile::DecelToStop,
    },
    Scenario {
        name: "lane_merge",
        weight: 1.0,
        actions: &["Merge"],
        action_texts: &["The car merges", "The car merges into traffic"],
        justifications: &[
            "because the lane is ending.",
            "because two lanes become one.",
        ],
        cause: Some("MergingTrafficSign"),
        profile: Profile::Merge,
    },
    Scenario {
        name: "pull_over",
        weight: 1.0,
        actions: &["PullOver"],
        action_texts: &["The car pulls over", "The car pulls over to the curb"],
        justifications: &[
            "to park on the side of the road.",
            "to let an ambulance pass.",
        ],
        cause: None,
        profile: Profile::PullOver,
    },
    Scenario {
        name: "yield",
        weight: 1.0,
        actions: &["Yield"],
        action_texts: &["The car yields", "The car waits"],
        justifications: &["to oncoming traffic.", "because of the yield sign."],
        cause: Some("RedYieldSign"),
        profile: Profile::Decelerate,
    },
];

const ENV: [&str; 12] = [
    "SolidRedLight",
    "SolidYellowLight",
    "YellowLeftArrowLight",
    "RedLeftArrowLight",
    "MergingTrafficSign",
    "NoLeftTurnSign",
    "NoRightTurnSign",
    "PedCrossingSign",
    "StopSign",
    "RedYieldSign",
    "SlowSign",
    "SolidGreenLight",
];
const HCS_VELOCITY: [&str; 5] = [
    "HCSKeep",
    "HCSAccelerate",
    "HCSDecelerate",
    "HCSStop",
    "HCSReverse",
];
const HCS_DIRECTION: [&str; 3] = ["HCSStraight", "HCSLeft", "HCSRight"];
pub const VIDEO_DIM: usize = 1024;
const VIDEO_LATENT: usize = 8;

#[derive(Debug, Clone)]
pub struct SynthConfig {
    pub n: usize,
    pub seed: u64,
    pub video: bool,
    /// Prefix of the generated ids (`<prefix>-<i>`).
    pub id_prefix: String,
}

/// One generated experience.
#[derive(Debug, Clone)]
pub struct SynthRow {
    pub id: String,
    /// The BDD-X scenario it was drawn from (`None` for DriveLM rows).
    pub scenario: Option<&'static Scenario>,
    pub video: Option<Vec<f32>>,
    pub control: Vec<f32>,
    pub predicates: Vec<&'static str>,
    pub text: String,
    pub payload: Value,
}

impl SynthRow {
    /// The experience as the ingest API takes it.
    pub fn to_json(&self) -> Value {
        let mut v = json!({
            "id": self.id,
            "control": self.control,
            "predicates": self.predicates,
            "text": self.text,
            "payload": self.payload,
        });
        if let Some(video) = &self.video {
            v["video"] = json!(video);
        }
        v
    }

    /// The experience, validated against `schema` like any client's.
    pub fn to_experience(&self, schema: &Schema) -> Result<Experience, FieldError> {
        validate(self.to_draft(), "", schema)
    }

    /// The experience as a client would send it, not validated yet.
    pub fn to_draft(&self) -> ExperienceDraft {
        let mut vectors = vec![("control".to_string(), Some(self.control.clone()))];
        if let Some(video) = &self.video {
            vectors.push(("video".to_string(), Some(video.clone())));
        }
        ExperienceDraft {
            id: Some(self.id.clone()),
            vectors,
            predicates: Some(self.predicates.iter().map(|p| p.to_string()).collect()),
            text: Some(self.text.clone()),
            text_embedding: None,
            payload: self.payload.as_object().cloned(),
            payload_text: None,
            unknown: vec![],
        }
    }
}

/// The generator; an iterator of [`SynthRow`]s.
pub struct Synth {
    cfg: SynthConfig,
    rng: Rng,
    projection: Vec<f32>,
    latent_dim: usize,
    i: usize,
    video_no: usize,
    clips_left: usize,
    video_latent: [f64; VIDEO_LATENT],
    prev: usize,
}

fn r3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

impl Synth {
    pub fn new(cfg: SynthConfig) -> Synth {
        let latent_dim = 3 * SCENARIOS.len() + 2 + VIDEO_LATENT;
        // The projection depends on a fixed seed only, so every dataset shares one "camera".
        let mut prng = Rng::new(0xC0FFEE);
        let projection = if cfg.video {
            (0..VIDEO_DIM * latent_dim)
                .map(|_| prng.normal() as f32)
                .collect()
        } else {
            Vec::new()
        };
        Synth {
            rng: Rng::new(cfg.seed),
            cfg,
            projection,
            latent_dim,
            i: 0,
            video_no: 0,
            clips_left: 0,
            video_latent: [0.0; VIDEO_LATENT],
            prev: 0,
        }
    }

    fn pick_scenario(&mut self) -> usize {
        let total: f64 = SCENARIOS.iter().map(|s| s.weight).sum();
        let mut x = self.rng.f64() * total;
        for (i, s) in SCENARIOS.iter().enumerate() {
            if x < s.weight {
                return i;
            }
            x -= s.weight;
        }
        SCENARIOS.len() - 1
    }

    /// Speed, curvature, acceleration, course (7 each) and the next (speed, course).
    fn control(&mut self, p: Profile) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>, f64, f64) {
        let r = &mut self.rng;
        let mut speed = vec![0.0; 8];
        let (v0, rate) = match p {
            Profile::Stopped => (r.range(0.0, 0.3), 0.0),
            Profile::DecelToStop => {
                let v0 = r.range(5.0, 14.0);
                (v0, -v0 / r.range(6.0, 8.0))
            }
            Profile::Decelerate | Profile::PullOver => (r.range(7.0, 16.0), -r.range(0.4, 1.2)),
            Profile::Accelerate => (r.range(0.0, 8.0), r.range(0.6, 1.5)),
            Profile::Keep => (r.range(4.0, 16.0), r.range(-0.1, 0.1)),
            Profile::TurnLeft | Profile::TurnRight => (r.range(3.0, 8.0), r.range(-0.3, 0.2)),
            Profile::LaneLeft | Profile::LaneRight | Profile::Merge => {
                (r.range(6.0, 15.0), r.range(-0.2, 0.3))
            }
        };
        for (t, s) in speed.iter_mut().enumerate() {
            *s = (v0 + rate * t as f64 + 0.08 * r.normal()).max(0.0);
            if p == Profile::Stopped {
                *s = (v0 * 0.1 + 0.02 * r.normal()).abs().min(0.3);
            }
        }
        let accel: Vec<f64> = (0..8)
            .map(|t| if t == 0 { rate * 2.0 } else { (speed[t] - speed[t - 1]) * 2.0 } + 0.05 * r.normal())
            .collect();
        let (curv_level, course_step) = match p {
            Profile::TurnLeft => (r.range(1.0, 5.0), -r.range(4.0, 14.0)),
            Profile::TurnRight => (-r.range(1.0, 5.0), r.range(4.0, 14.0)),
            Profile::LaneLeft => (r.range(0.1, 0.5), -r.range(0.5, 2.0)),
            Profile::LaneRight | Profile::Merge | Profile::PullOver => {
                (-r.range(0.1, 0.5), r.range(0.5, 2.0))
            }
            _ => (0.0, 0.0),
        };
        let curvature: Vec<f64> = (0..8).map(|_| curv_level + 0.05 * r.normal()).collect();
        let course: Vec<f64> = (0..8).map(|_| course_step + 0.3 * r.normal()).collect();
        let round = |v: &[f64]| v[..7].iter().map(|x| r3(*x)).collect::<Vec<_>>();
        (
            round(&speed),
            round(&curvature),
            round(&accel),
            round(&course),
            r3(speed[7]),
            r3(course[7]),
        )
    }

    fn hcs(&mut self, p: Profile, speed: &[f64]) -> (&'static str, &'static str) {
        let last = speed[6];
        let delta = speed[6] - speed[3];
        let mut vel = if last < 0.5 {
            "HCSStop"
        } else if delta < -0.8 {
            "HCSDecelerate"
        } else if delta > 0.8 {
            "HCSAccelerate"
        } else {
            "HCSKeep"
        };
        let mut dir = match p {
            Profile::TurnLeft | Profile::LaneLeft => "HCSLeft",
            Profile::TurnRight | Profile::LaneRight | Profile::Merge | Profile::PullOver => {
                "HCSRight"
            }
            _ => "HCSStraight",
        };
        if self.rng.bernoulli(0.1) {
            vel = HCS_VELOCITY[self.rng.below(4)];
        }
        if self.rng.bernoulli(0.1) {
            dir = HCS_DIRECTION[self.rng.below(3)];
        }
        (vel, dir)
    }

    fn video(&mut self, scenario: usize, speed: &[f64], curvature: &[f64]) -> Vec<f32> {
        let mut z = vec![0f32; self.latent_dim];
        z[scenario * 3..scenario * 3 + 3]
            .iter_mut()
            .for_each(|v| *v = 1.0);
        let base = 3 * SCENARIOS.len();
        z[base] = (speed.iter().sum::<f64>() / 70.0) as f32;
        z[base + 1] = (curvature.iter().sum::<f64>() / 7.0) as f32;
        for (j, l) in self.video_latent.iter().enumerate() {
            z[base + 2 + j] = *l as f32 * 0.7;
        }
        let mut v = vec![0f32; VIDEO_DIM];
        for (d, out) in v.iter_mut().enumerate() {
            let row = &self.projection[d * self.latent_dim..(d + 1) * self.latent_dim];
            *out = row.iter().zip(&z).map(|(a, b)| a * b).sum::<f32>()
                + 4.0 * self.rng.normal() as f32;
        }
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        v.iter_mut().for_each(|x| *x /= n);
        v
    }
}

impl Iterator for Synth {
    type Item = SynthRow;

    fn next(&mut self) -> Option<SynthRow> {
        if self.i >= self.cfg.n {
            return None;
        }
        if self.clips_left == 0 {
            self.video_no += 1;
            self.clips_left = 4 + self.rng.below(9);
            for l in self.video_latent.iter_mut() {
                *l = self.rng.normal();
            }
            self.prev = self.pick_scenario();
        }
        self.clips_left -= 1;
        let si = if self.rng.bernoulli(0.5) {
            self.prev
        } else {
            self.pick_scenario()
        };
        self.prev = si;
        let sc = &SCENARIOS[si];
        let (speed, curvature, accel, course, next_speed, next_course) = self.control(sc.profile);
        let mut predicates: Vec<&'static str> = Vec::new();
        for e in ENV {
            let fires = if Some(e) == sc.cause {
                self.rng.bernoulli(0.85)
            } else {
                self.rng.bernoulli(0.01)
            };
            if fires {
                predicates.push(e);
            }
        }
        let (vel, dir) = self.hcs(sc.profile, &speed);
        predicates.push(vel);
        predicates.push(dir);
        let action = sc.action_texts[self.rng.below(sc.action_texts.len())];
        let justification = sc.justifications[self.rng.below(sc.justifications.len())];
        let video = self.cfg.video.then(|| self.video(si, &speed, &curvature));
        let video_id = format!("{}-video-{:06}", self.cfg.id_prefix, self.video_no);
        let id = format!("{}-{}", self.cfg.id_prefix, self.i);
        let control: Vec<f32> = speed
            .iter()
            .chain(&curvature)
            .chain(&accel)
            .chain(&course)
            .map(|x| *x as f32)
            .collect();
        let payload = json!({
            "clip": format!("{video_id}_{:02}", self.clips_left),
            "video_id": video_id,
            "split": "synth",
            "scenario": sc.name,
            "action": action,
            "justification": justification,
            "action_predicates": sc.actions,
            "next": {"speed": next_speed, "course": next_course},
            "control": {"speed": speed, "curvature": curvature, "acceleration": accel, "course": course},
        });
        self.i += 1;
        Some(SynthRow {
            id,
            scenario: Some(sc),
            video,
            control,
            predicates,
            text: scenario_text(action, justification),
            payload,
        })
    }
}

// --- DriveLM ---

/// DriveLM behaviours: a speed class and a steering class (the MLN's 4 x 3 action predicates).
const DLM_SPEEDS: [(&str, &str, f64); 4] = [
    ("Normal", "driving with normal speed", 5.0),
    ("Fast", "driving fast", 10.0),
    ("Slow", "driving slowly", 2.0),
    ("Stop", "not moving", 0.0),
];
const DLM_STEERS: [(&str, &str, f64); 3] = [
    ("Straight", "going straight", 0.0),
    ("Left", "steering to the left", 0.15),
    ("Right", "steering to the right", -0.15),
];
/// Signs, lights and lane markings with the action predicates each forbids in
/// schemas/drivelm.mln; a generated scene only shows one its behaviour obeys.
const DLM_ENV: [(&str, &str); 13] = [
    ("SolidRedLight", "Fast"),
    ("SolidYellowLight", "Fast"),
    ("MergingTrafficSign", "Fast"),
    ("RedYieldSign", "Fast"),
    ("SlowSign", "Fast"),
    ("NoLeftTurnSign", "Left"),
    ("NoRightTurnSign", "Right"),
    ("SingleSolidWhiteLineLeft", "Left"),
    ("SingleSolidWhiteLineRight", "Right"),
    ("DoubleSolidWhiteLineLeft", "Left"),
    ("DoubleSolidWhiteLineRight", "Right"),
    ("SolidGreenLight", ""),
    ("PedCrossingSign", ""),
];
const DLM_CAMERAS: [&str; 6] = [
    "CAM_FRONT",
    "CAM_FRONT_LEFT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
];
/// Options per generated behaviour question.
const DLM_OPTIONS: usize = 4;

/// The option sentence of a behaviour as DriveLM words it ("The ego vehicle is ...").
fn dlm_option(speed: usize, steer: usize) -> String {
    format!(
        "The ego vehicle is {}. The ego vehicle is {}.",
        DLM_STEERS[steer].1, DLM_SPEEDS[speed].1
    )
}

/// A seeded generator of DriveLM-shaped experiences (schemas/drivelm.json): per experience a
/// behaviour (speed x steering class), a 42-float control history that follows it (7 (x, y)
/// positions, speeds and orientations, channel-major, positions relative to the current frame),
/// HCS predicates read off it (swapped for a random one of their group with probability 0.1), at
/// most one sign/light/lane predicate the behaviour obeys, an optional 1024-d video embedding (a
/// random projection of the behaviour plus noise) and the payload fields the drive reads
/// (`images`, `safe_actions`, `behavior_question` with 4 options, `behavior_answer`,
/// `future_positions`) plus the ground truth `action_predicates`.
pub struct DriveLmSynth {
    cfg: SynthConfig,
    rng: Rng,
    projection: Vec<f32>,
    i: usize,
}

const DLM_LATENT: usize = DLM_SPEEDS.len() + DLM_STEERS.len();

impl DriveLmSynth {
    pub fn new(cfg: SynthConfig) -> DriveLmSynth {
        let mut prng = Rng::new(0xD121E);
        let projection = if cfg.video {
            (0..VIDEO_DIM * DLM_LATENT)
                .map(|_| prng.normal() as f32)
                .collect()
        } else {
            Vec::new()
        };
        DriveLmSynth {
            rng: Rng::new(cfg.seed),
            cfg,
            projection,
            i: 0,
        }
    }

    /// Past positions (oldest first, ending at the origin), speeds, orientations and the 6
    /// future positions of a constant-speed, constant-yaw-rate trajectory.
    #[allow(clippy::type_complexity)]
    fn trajectory(&mut self, speed: usize, steer: usize) -> [Vec<(f64, f64)>; 4] {
        let v = (DLM_SPEEDS[speed].2 * self.rng.range(0.8, 1.2)).max(0.0);
        let yaw_rate = DLM_STEERS[steer].2 * self.rng.range(0.7, 1.3);
        let dt = 0.5;
        // Integrate from 6 steps back to 6 steps ahead, heading 0 (along +y) at the current frame.
        let mut states = Vec::with_capacity(13);
        for k in -6i32..=6 {
            let t = f64::from(k) * dt;
            let h = yaw_rate * t;
            let (x, y) = if yaw_rate.abs() < 1e-9 {
                (0.0, v * t)
            } else {
                let r = v / yaw_rate;
                (r * (1.0 - h.cos()), r * h.sin())
            };
            let noise = 0.02 * v.max(0.1);
            states.push((
                r3(x + noise * self.rng.normal()),
                r3(y + noise * self.rng.normal()),
                h,
            ));
        }
        let past = &states[..7];
        let positions = past.iter().map(|s| (s.0, s.1)).collect();
        let speeds = past
            .iter()
            .map(|s| (r3(-v * s.2.sin()), r3(v * s.2.cos())))
            .collect();
        let orientations = past
            .iter()
            .map(|s| (r3(-s.2.sin()), r3(s.2.cos())))
            .collect();
        let future = states[7..].iter().map(|s| (s.0, s.1)).collect();
        [positions, speeds, orientations, future]
    }

    fn hcs(&mut self, speed: usize, steer: usize) -> (&'static str, &'static str) {
        let sp = if self.rng.bernoulli(0.1) {
            self.rng.below(DLM_SPEEDS.len())
        } else {
            speed
        };
        let st = if self.rng.bernoulli(0.1) {
            self.rng.below(DLM_STEERS.len())
        } else {
            steer
        };
        (DLM_HCS_SPEED[sp], DLM_HCS_STEER[st])
    }

    fn video(&mut self, speed: usize, steer: usize) -> Vec<f32> {
        let mut latent = [0.0f32; DLM_LATENT];
        latent[speed] = 3.0;
        latent[DLM_SPEEDS.len() + steer] = 3.0;
        let mut v: Vec<f32> = (0..VIDEO_DIM)
            .map(|d| {
                let row = &self.projection[d * DLM_LATENT..(d + 1) * DLM_LATENT];
                let signal: f32 = row.iter().zip(&latent).map(|(a, b)| a * b).sum();
                signal + 2.0 * self.rng.normal() as f32
            })
            .collect();
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
        v.iter_mut().for_each(|x| *x /= norm);
        v
    }
}

const DLM_HCS_SPEED: [&str; 4] = ["HCSNormal", "HCSFast", "HCSSlow", "HCSStop"];
const DLM_HCS_STEER: [&str; 3] = ["HCSStraight", "HCSLeft", "HCSRight"];

impl Iterator for DriveLmSynth {
    type Item = SynthRow;

    fn next(&mut self) -> Option<SynthRow> {
        if self.i >= self.cfg.n {
            return None;
        }
        let id = format!("{}-{}", self.cfg.id_prefix, self.i);
        let speed = self.rng.below(DLM_SPEEDS.len());
        // Standing still has no steering.
        let steer = if DLM_SPEEDS[speed].0 == "Stop" {
            0
        } else {
            self.rng.below(DLM_STEERS.len())
        };
        let [positions, speeds, orientations, future] = self.trajectory(speed, steer);
        let control: Vec<f32> = positions
            .iter()
            .chain(&speeds)
            .chain(&orientations)
            .flat_map(|&(x, y)| [x as f32, y as f32])
            .collect();
        let mut predicates: Vec<&'static str> = Vec::new();
        if self.rng.bernoulli(0.5) {
            let (env, forbids) = DLM_ENV[self.rng.below(DLM_ENV.len())];
            if forbids != DLM_SPEEDS[speed].0 && forbids != DLM_STEERS[steer].0 {
                predicates.push(env);
            }
        }
        let (hs, hd) = self.hcs(speed, steer);
        predicates.push(hs);
        predicates.push(hd);
        // The true behaviour plus 3 distinct others, in random order.
        let mut options = vec![(speed, steer)];
        while options.len() < DLM_OPTIONS {
            let o = (
                self.rng.below(DLM_SPEEDS.len()),
                self.rng.below(DLM_STEERS.len()),
            );
            if !options.contains(&o) {
                options.push(o);
            }
        }
        for k in (1..options.len()).rev() {
            options.swap(k, self.rng.below(k + 1));
        }
        let letter = |k: usize| (b'A' + k as u8) as char;
        let answer = options
            .iter()
            .position(|&o| o == (speed, steer))
            .map_or('A', letter);
        let listed: Vec<String> = options
            .iter()
            .enumerate()
            .map(|(k, &(sp, st))| format!("{}. {}", letter(k), dlm_option(sp, st)))
            .collect();
        let question = format!(
            "Predict the behavior of the ego vehicle. Please select the correct answer from the following options: {}",
            listed.join(" ")
        );
        let safe_actions = match DLM_SPEEDS[speed].0 {
            "Stop" => "Keep stopped, wait for the way to clear.",
            "Slow" => "Slow down, keep a safe distance.",
            "Fast" => "Accelerate and keep the lane.",
            _ => "Keep going at the same speed.",
        };
        let video = self.cfg.video.then(|| self.video(speed, steer));
        let images: Vec<String> = DLM_CAMERAS
            .iter()
            .map(|c| format!("samples/{c}/{id}.jpg"))
            .collect();
        let payload = json!({
            "split": "synth",
            "images": images,
            "safe_actions": safe_actions,
            "behavior_question": question,
            "behavior_answer": answer.to_string(),
            "future_positions": future.iter().map(|&(x, y)| [x, y]).collect::<Vec<_>>(),
            "action_predicates": [DLM_SPEEDS[speed].0, DLM_STEERS[steer].0],
        });
        self.i += 1;
        Some(SynthRow {
            id,
            scenario: None,
            video,
            control,
            predicates,
            text: format!("{} {}", dlm_option(speed, steer), safe_actions),
            payload,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use safeauto_storage::experience::parse_experience;

    #[test]
    fn is_seeded_valid_and_follows_its_latent_structure() {
        let cfg = SynthConfig {
            n: 400,
            seed: 7,
            video: true,
            id_prefix: "s".into(),
        };
        let a: Vec<SynthRow> = Synth::new(cfg.clone()).collect();
        let b: Vec<SynthRow> = Synth::new(cfg).collect();
        assert_eq!(a.len(), 400);
        assert_eq!(a[123].to_json(), b[123].to_json(), "same seed, same data");
        let schema = Schema::builtin("bddx").unwrap();
        for r in &a {
            let via_json = parse_experience(&r.to_json(), "", &schema).unwrap();
            assert_eq!(r.to_experience(&schema).unwrap(), via_json);
        }
        // Stopped scenarios end near zero speed; accelerating ones end faster than they start.
        for r in &a {
            match r.scenario.unwrap().profile {
                Profile::Stopped => assert!(r.control[6] < 0.5, "{}", r.id),
                Profile::Accelerate => assert!(r.control[6] > r.control[0], "{}", r.id),
                _ => {}
            }
        }
        // Video embeddings of one scenario are closer to each other than to other scenarios'.
        let dot = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(a, b)| a * b).sum::<f32>();
        let (mut same, mut diff, mut ns, mut nd) = (0f32, 0f32, 0, 0);
        for i in 0..100 {
            for j in (i + 1)..100 {
                let d = dot(a[i].video.as_ref().unwrap(), a[j].video.as_ref().unwrap());
                if a[i].scenario.unwrap().name == a[j].scenario.unwrap().name {
                    same += d;
                    ns += 1;
                } else {
                    diff += d;
                    nd += 1;
                }
            }
        }
        assert!(same / ns as f32 > diff / nd as f32 + 0.05);
    }

    #[test]
    fn drivelm_rows_validate_and_their_answer_is_the_behaviour_the_mln_allows() {
        let schema = Schema::builtin("drivelm").unwrap();
        let cfg = SynthConfig {
            n: 200,
            seed: 9,
            video: true,
            id_prefix: "dl".into(),
        };
        let a: Vec<SynthRow> = DriveLmSynth::new(cfg.clone()).collect();
        let b: Vec<SynthRow> = DriveLmSynth::new(cfg).collect();
        assert_eq!(a.len(), 200);
        let mut answers = std::collections::BTreeSet::new();
        for (r, r2) in a.iter().zip(&b) {
            assert_eq!(r.control, r2.control, "seeded");
            let e = r.to_experience(&schema).unwrap();
            assert_eq!(e.vectors["control"].len(), 42);
            assert_eq!(e.vectors["video"].len(), VIDEO_DIM);
            let p = &r.payload;
            let q = p["behavior_question"].as_str().unwrap();
            let options = safeauto_pipeline::parser::drivelm_options(q);
            assert_eq!(options.len(), DLM_OPTIONS, "{q}");
            let letter = p["behavior_answer"]
                .as_str()
                .unwrap()
                .chars()
                .next()
                .unwrap();
            answers.insert(letter);
            let chosen = options.iter().find(|o| o.letter == letter).unwrap();
            let mut want: Vec<String> =
                serde_json::from_value(p["action_predicates"].clone()).unwrap();
            let mut got = chosen.predicates.clone();
            want.sort();
            got.sort();
            assert_eq!(got, want, "{q} -> {letter}");
            // No shown sign or marking forbids the recorded behaviour.
            for (env, forbids) in DLM_ENV {
                if r.predicates.contains(&env) {
                    assert!(!want.iter().any(|w| w == forbids), "{env} vs {want:?}");
                }
            }
            assert_eq!(p["images"].as_array().unwrap().len(), 6);
            assert_eq!(p["future_positions"].as_array().unwrap().len(), 6);
        }
        assert!(
            answers.len() >= 3,
            "answers spread over the letters: {answers:?}"
        );
    }
}
