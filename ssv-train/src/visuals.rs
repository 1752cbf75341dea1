//! Pictures a person can look at: sample grids, viewpoint sweeps, loss curves.
