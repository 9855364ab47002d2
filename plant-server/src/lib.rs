//! plant-server library.
