"""Real recordings: import into the dataset schema (`importing`), the split by insertion
(`split`), open-loop replay against a recording (`replay`), fitting a preset to recordings
(`calibrate`) and the real-data learning curve (`learning_curve`)."""
