//! The workspace's integration tests, one binary: each module is one area (its own doc
//! says which), and each test runs in a process of its own under nextest. One binary links
//! the host, tch and libtorch once, where 21 did it 21 times.

mod cell;
mod cli_errors;
mod contract;
mod datasets;
mod device;
mod disturbances;
mod expansion;
mod finetune;
mod flags;
mod fuzz;
mod isolation;
mod kills;
mod light_build;
mod model_eval;
mod model_files;
mod new_skill;
mod open_loop;
mod perception;
mod plugins;
mod reference;
mod regression;
mod sequences;
mod serve;
mod shards;
mod training;
