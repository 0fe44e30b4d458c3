//! One module per command: its flags (`Args`, whose doc comments are its `--help`) and
//! `run`, which does it and gives the exit code. Each names its reference page in
//! `docs/commands/`.

pub mod analyze;
pub mod check;
pub mod design;
pub mod export;
pub mod probe;
pub mod recover;
pub mod rt_check;
pub mod run;
pub mod sweep;
