//! Plots and written reports (PNG via plotters). Turns recorded results into figures; runs nothing.

pub mod experiment;
pub mod plot;
