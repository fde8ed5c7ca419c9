# Your own data in the package format (docs/data.md): data=custom data.path=/path/to/file.parquet
# The name (output folders) and the report suffix derive from the file: custom-<stem>-<hash of its
# resolved path>, so two files never share results; set data.name to choose one yourself.
defaults:
  - schema
name: ${carfollow.data_name:${data.path}}
# empty: data.path is required (a "???" here would not override the schema's synthetic path)
path: ""
format: auto
report_suffix: -${data.name}
