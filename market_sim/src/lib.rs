//! market_sim: see README.
