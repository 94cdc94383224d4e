//! Suites, cells, run directories and reports. Built in the grid and report issues.
