"""The paper's baselines (section 7.3), rebuilt from each method's core idea on the same
harness as DVSE: same windows, same training loop, same outage protocol."""
