//! Experiment reports: the table of metrics a graph collects
//! ([`table`]), plots of one metric against another per method ([`plot`]),
//! figures at equal error ([`equal`]) and bounds that fail a run ([`check`]).
//! None of it knows about BTFs; the `Report` and `Assert` nodes are thin
//! adapters over these functions.

pub mod check;
pub mod equal;
pub mod plot;
pub mod table;

pub use check::{violation, Check};
pub use equal::EqualErrorSpec;
pub use plot::PlotSpec;
pub use table::{Row, Table};
