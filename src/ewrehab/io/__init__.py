"""Reading recordings (CSV, Parquet, XDF) at the edge, converting units to SI."""
