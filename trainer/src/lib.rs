//! Evolution strategies, rewards, curricula and evaluation.
