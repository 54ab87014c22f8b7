//! Markov Logic Network engine for SafeAuto's post-safety verification.
//!
//! Propositional MLNs over one scenario constant: an Alchemy-style rule file, an ordered list of
//! allowed action worlds, exact inference by enumeration (compiled to bit operations), the
//! verification verdict on an MLLM's actions, discriminative weight learning, a seeded simulator
//! of rare situations, data loaders and evaluation on BDD-X.
//!
//! ```
//! use safeauto_mln::{Engine, Evidence};
//! let rules = "Accelerate(s)\nStop(s)\n*SolidRedLight(s)\n*MLLMAccelerate(s)\n\
//!              SolidRedLight(x) => !Accelerate(x).\n\
//!              1.2  MLLMAccelerate(x) => Accelerate(x)\n";
//! let (engine, warnings) = Engine::from_sources(rules, "demo.mln", Some(("Accelerate\nStop\n", "demo.worlds")), None, true)?;
//! assert!(warnings.is_empty());
//! let v = engine.verify(&["Accelerate".into()], &["SolidRedLight".into()])?;
//! assert_eq!(v.map_world, vec!["Stop"]);
//! assert_eq!(v.suggestion, "The ego vehicle should stop.");
//! let inf = engine.infer(&Evidence::from_true_names(&["MLLMAccelerate"]))?;
//! assert!(inf.marginals.get("Accelerate").unwrap() > 0.7);
//! # Ok::<(), safeauto_mln::MlnError>(())
//! ```
//!
//! Module map: [`syntax`] (lexer, parser) → [`program`] (declarations, formulas) + [`worlds`] +
//! [`weights`] → [`engine`] (compiled inference) → [`verify`], [`learn`], [`structure`],
//! [`simulate`], [`eval`]; [`dataset`] loads examples; [`commands`] is what the CLI calls.

pub mod commands;
mod compile;
pub mod dataset;
pub mod engine;
pub mod error;
pub mod eval;
pub mod evidence;
pub mod learn;
pub mod program;
pub mod simulate;
pub mod structure;
pub mod suggestion;
pub mod syntax;
pub mod verify;
pub mod weights;
pub mod worlds;

pub use engine::{Engine, Inference, NamedValues, WorldProbability};
pub use error::{Location, MlnError, Warning};
pub use evidence::Evidence;
pub use verify::{MllmWorldStatus, Verdict, ViolatedRule};
