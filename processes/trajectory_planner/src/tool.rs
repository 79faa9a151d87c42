//! Offline tools (placeholder).
