//! The TD-MPC agent (Hansen, Wang, Su 2022). Built in the TD-MPC issue.
