//! CLI commands of the downstream stages: `mln`, `drive`, `eval`.

use clap::Subcommand;

use super::CliError;

#[derive(Subcommand, Debug)]
pub enum MlnCmd {}

#[derive(Subcommand, Debug)]
pub enum EvalCmd {}

pub fn mln(cmd: MlnCmd) -> Result<(), CliError> {
    match cmd {}
}

pub fn eval(cmd: EvalCmd) -> Result<(), CliError> {
    match cmd {}
}
