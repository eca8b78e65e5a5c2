//! Wire types (being written)
