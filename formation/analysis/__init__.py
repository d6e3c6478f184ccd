"""What a run's tables mean: error series, ``metrics.json``, recoveries, the real-time verdict,
string stability and the figures. Reads tables; starts nothing."""
