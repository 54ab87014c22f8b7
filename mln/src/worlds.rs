//! The allowed-worlds file: one world per line, its true action predicates comma-separated
//! (`none` for the world with no action true). Order matters: it breaks MAP ties.

use crate::error::{Location, MlnError};
use crate::program::Program;
use crate::syntax::strip_comments;

/// Parses a worlds file into lists of action-predicate indices (into `program.predicates`).
pub fn parse_worlds(
    text: &str,
    file: &str,
    program: &Program,
) -> Result<Vec<Vec<usize>>, MlnError> {
    let clean = strip_comments(text, file)?;
    let mut worlds: Vec<Vec<usize>> = Vec::new();
    for (i, line) in clean.lines().enumerate() {
        let trimmed = line.trim();
        if trimmed.is_empty() {
            continue;
        }
        let loc = |column: usize| Location {
            file: file.into(),
            line: i + 1,
            column,
        };
        let mut world = Vec::new();
        if trimmed != "none" {
            let mut column = 1;
            for part in line.split(',') {
                let name = part.trim();
                let col = column + part.len() - part.trim_start().len();
                column += part.chars().count() + 1;
                let Some(idx) = program.predicate_index(name) else {
                    return Err(MlnError::UndeclaredPredicate {
                        location: loc(col),
                        name: name.into(),
                    });
                };
                if program.predicates[idx].observed {
                    return Err(MlnError::BadWorldAtom {
                        location: loc(col),
                        name: name.into(),
                        what: "declared observed (`*`)".into(),
                    });
                }
                if !world.contains(&idx) {
                    world.push(idx);
                }
            }
        }
        world.sort_unstable();
        if worlds.contains(&world) {
            return Err(MlnError::DuplicateWorld {
                location: loc(1),
                world: trimmed.into(),
            });
        }
        worlds.push(world);
    }
    if worlds.is_empty() {
        return Err(MlnError::Invalid {
            file: file.into(),
            message: "the worlds file lists no world".into(),
        });
    }
    Ok(worlds)
}
