//! The paper in code.
