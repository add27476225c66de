//! The decoupled closed loop (paper §III-F).
