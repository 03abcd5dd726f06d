//! Cross-process integration tests (real binaries, real shared memory).
