//! grid_sim: see README.
