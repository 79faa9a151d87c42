//! Offline tool: replay recorded measurements through the filter (`demait tool estimate`).
