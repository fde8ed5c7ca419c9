# Your own data in the package format (docs/data.md): data=custom data.path=/path/to/file.parquet
defaults:
  - schema
name: custom
# empty: data.path is required (a "???" here would not override the schema's synthetic path)
path: ""
format: auto
report_suffix: -custom
