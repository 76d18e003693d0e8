//! The inference report (`poses.json` and its JSON-lines and CSV forms), written as samples
//! come, through the library's report types. Its JSON schema is `schema/poses.schema.json`.

use std::io::Write;

use raptr::report::{ReportHeader, SampleEntry, Summary};
use raptr::{Joint, Pose, SampleOutcome};

use crate::args::Format;

/// Writes a report as its samples come: the header first, then each sample, so that memory
/// does not grow with the number of samples. JSON is `{header fields, "samples": [...],
/// "summary": {...}}` (the schema's document), JSON lines `{"header": ...}`, one sample a line,
/// then `{"summary": ...}`; CSV one row a joint, and one row for a failed sample.
pub struct ReportWriter<'a> {
    out: &'a mut dyn Write,
    format: Format,
    summary: Summary,
}

/// The CSV columns, in order.
const CSV_COLUMNS: &str = "file,index,pose,query,score,stage,joint,world_x,world_y,world_z,\
radar_x,radar_y,radar_z,normalized_x,normalized_y,normalized_z,pixel_u,pixel_v,error_kind,error";

impl<'a> ReportWriter<'a> {
    /// Writes the header (or the CSV column names).
    pub fn start(
        out: &'a mut dyn Write,
        format: Format,
        header: &ReportHeader,
    ) -> anyhow::Result<Self> {
        match format {
            Format::Json => {
                let head = serde_json::to_string_pretty(header)?;
                let open = head.strip_suffix("\n}").expect("a JSON object");
                write!(out, "{open},\n  \"samples\": [")?;
            }
            Format::Jsonl => {
                // Written directly, not through a JSON value (which would widen f32 to f64).
                writeln!(out, "{{\"header\":{}}}", serde_json::to_string(header)?)?;
            }
            Format::Csv => writeln!(out, "{CSV_COLUMNS}")?,
        }
        Ok(Self {
            out,
            format,
            summary: Summary::default(),
        })
    }

    /// Writes sample `index` of `file`: its poses or its error.
    pub fn sample(
        &mut self,
        file: &str,
        index: usize,
        outcome: &SampleOutcome,
    ) -> anyhow::Result<()> {
        let entry = SampleEntry::new(file, index, outcome.as_deref());
        let out = &mut *self.out;
        match self.format {
            Format::Json => {
                let separator = if self.summary.samples == 0 { "" } else { "," };
                let text = serde_json::to_string_pretty(&entry)?.replace('\n', "\n    ");
                write!(out, "{separator}\n    {text}")?;
            }
            Format::Jsonl => {
                serde_json::to_writer(&mut *out, &entry)?;
                writeln!(out)?;
            }
            Format::Csv => write_csv_rows(out, &entry)?,
        }
        self.summary.samples += 1;
        self.summary.failed += usize::from(outcome.is_err());
        Ok(())
    }

    /// Closes the document with its summary; returns how many samples failed.
    pub fn finish(self) -> anyhow::Result<usize> {
        let summary = serde_json::to_string(&self.summary)?;
        match self.format {
            Format::Json => {
                let close = if self.summary.samples == 0 {
                    "]"
                } else {
                    "\n  ]"
                };
                writeln!(self.out, "{close},\n  \"summary\": {summary}\n}}")?;
            }
            Format::Jsonl => writeln!(self.out, "{{\"summary\":{summary}}}")?,
            Format::Csv => {}
        }
        Ok(self.summary.failed)
    }
}

/// A sample's CSV rows: one a joint of every pose (its refined joints, then its initial ones
/// when asked for), one row with the error, or one row with empty pose columns for a sample
/// without poses.
fn write_csv_rows(out: &mut dyn Write, entry: &SampleEntry) -> std::io::Result<()> {
    let sample = format!("{},{}", csv_field(&entry.file), entry.index);
    if let Some(e) = &entry.error {
        let kind = serde_json::to_value(e.kind).expect("a kind serialises");
        let kind = kind.as_str().unwrap_or_default();
        let empty = ",".repeat(16);
        return writeln!(out, "{sample}{empty},{kind},{}", csv_field(&e.message));
    }
    if entry.poses.as_deref().is_none_or(<[Pose]>::is_empty) {
        // Processed, nobody found: one row, so that it does not read as not processed.
        return writeln!(out, "{sample}{},,", ",".repeat(16));
    }
    for (p, pose) in entry.poses.iter().flatten().enumerate() {
        let stages = [
            ("refined", Some(&pose.joints)),
            ("initial", pose.initial_joints.as_ref()),
        ];
        for (stage, joints) in stages {
            for j in joints.into_iter().flatten() {
                let pose_columns = format!("{p},{},{},{stage}", pose.query, pose.score);
                writeln!(out, "{sample},{pose_columns},{},,", joint_columns(j))?;
            }
        }
    }
    Ok(())
}

/// A joint's CSV columns from `joint` to `pixel_v`.
fn joint_columns(j: &Joint) -> String {
    let [wx, wy, wz] = j.world;
    let [rx, ry, rz] = j.radar;
    let [nx, ny, nz] = j.normalized;
    let (u, v) = j.pixel.map_or((String::new(), String::new()), |[u, v]| {
        (u.to_string(), v.to_string())
    });
    let name = csv_field(&j.name);
    format!("{name},{wx},{wy},{wz},{rx},{ry},{rz},{nx},{ny},{nz},{u},{v}")
}

/// Quotes a CSV field when it holds a comma, quote or newline.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}
