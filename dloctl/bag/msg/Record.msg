# One dloctl IterationRecord, lossless: the JSON object of its trace.jsonl line (dloctl.loop.records.to_row).
std_msgs/Header header
uint32 iteration
uint32 schema_version
string row_json
