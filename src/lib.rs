//! Root package: holds the end-to-end tests and benches of the workspace.
