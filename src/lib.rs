//! Meso
