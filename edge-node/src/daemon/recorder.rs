//! Recording everything the radio reported into capture files (format v1), rotated by size, so
//! field data can be replayed later. A capture's header must declare every device, so a new
//! device appearing also starts a new file (with the longer list).

use std::collections::BTreeSet;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use cirrus_protocol::capture::{CaptureDevice, CaptureWriter, Header, Record};
use cirrus_protocol::{DeviceId, Name};

/// A rotating capture writer.
#[derive(Debug)]
pub struct Recorder {
    path: PathBuf,
    max_bytes: u64,
    keep: u32,
    site: Name,
    preamble_symbols: u32,
    devices: BTreeSet<DeviceId>,
    open: Option<(CaptureWriter, BufWriter<File>, u64)>,
    /// Records refused by the capture writer (time going back, non-finite values).
    pub refused: u64,
}

fn devices_of(r: &Record) -> [Option<DeviceId>; 2] {
    match r {
        Record::Cir(c) => [Some(c.rx), Some(c.tx)],
        Record::Range(x) => [Some(x.a), Some(x.b)],
        Record::Odometry(o) => [Some(o.device), None],
        Record::Imu(i) => [Some(i.device), None],
    }
}

impl Recorder {
    /// A recorder writing `path` (and `path.1` … `path.<keep>` when rotating).
    pub fn new(
        path: PathBuf,
        max_bytes: u64,
        keep: u32,
        site: Name,
        preamble_symbols: u32,
        device: DeviceId,
    ) -> Self {
        Self {
            path,
            max_bytes,
            keep,
            site,
            preamble_symbols,
            devices: BTreeSet::from([device]),
            open: None,
            refused: 0,
        }
    }

    fn rotated(&self, n: u32) -> PathBuf {
        let mut s = self.path.clone().into_os_string();
        s.push(format!(".{n}"));
        PathBuf::from(s)
    }

    fn rotate(&mut self) -> std::io::Result<()> {
        if let Some((_, mut w, _)) = self.open.take() {
            w.flush()?;
        }
        if !self.path.exists() {
            return Ok(());
        }
        for n in (1..self.keep).rev() {
            let from = self.rotated(n);
            if from.exists() {
                std::fs::rename(&from, self.rotated(n + 1))?;
            }
        }
        if self.keep > 0 {
            std::fs::rename(&self.path, self.rotated(1))?;
        } else {
            std::fs::remove_file(&self.path)?;
        }
        Ok(())
    }

    fn start(&mut self) -> std::io::Result<()> {
        self.rotate()?;
        let header = Header {
            site: self.site.clone(),
            radio: "dw1000".into(),
            sample_period_ns: cirrus_protocol::DW1000_SAMPLE_PERIOD_NS,
            preamble_symbols: self.preamble_symbols,
            devices: self
                .devices
                .iter()
                .map(|&id| CaptureDevice {
                    id,
                    pos: None,
                    attitude: None,
                })
                .collect(),
        };
        let (writer, line) =
            CaptureWriter::new(&header).map_err(|e| std::io::Error::other(e.to_string()))?;
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        let mut out = BufWriter::new(File::create(&self.path)?);
        writeln!(out, "{line}")?;
        self.open = Some((writer, out, line.len() as u64 + 1));
        Ok(())
    }

    /// Append a record, rotating first when the file is full or the record names a device
    /// the current header does not declare.
    pub fn record(&mut self, r: &Record) -> std::io::Result<()> {
        let mut new_device = false;
        for d in devices_of(r).into_iter().flatten() {
            new_device |= self.devices.insert(d);
        }
        let full = self
            .open
            .as_ref()
            .is_some_and(|(_, _, n)| *n >= self.max_bytes);
        if self.open.is_none() || new_device || full {
            self.start()?;
        }
        let Some((writer, out, bytes)) = self.open.as_mut() else {
            return Ok(());
        };
        match writer.record(r) {
            Ok(line) => {
                writeln!(out, "{line}")?;
                *bytes += line.len() as u64 + 1;
            }
            Err(_) => self.refused += 1,
        }
        Ok(())
    }

    /// Write out what is buffered.
    pub fn flush(&mut self) -> std::io::Result<()> {
        if let Some((_, w, _)) = self.open.as_mut() {
            w.flush()?;
        }
        Ok(())
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cirrus_protocol::capture::{self, OnBadLine, RangeRecord};

    #[test]
    fn rotates_by_size_and_on_new_devices_and_every_file_reads_back() {
        let dir = std::env::temp_dir().join(format!("cirrus-recorder-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("rec.jsonl");
        let mut r = Recorder::new(
            path.clone(),
            4096,
            3,
            Name::new("home").unwrap(),
            128,
            DeviceId(1),
        );
        let range = |t: f64, b: u16| {
            Record::Range(RangeRecord {
                t,
                a: DeviceId(1),
                b: DeviceId(b),
                range_m: 2.0,
            })
        };
        r.record(&range(0.0, 2)).unwrap();
        // 200 ranges of ≈ 60 bytes: a few rotations at 4096 bytes.
        for k in 1..200 {
            r.record(&range(f64::from(k), 2)).unwrap();
        }
        // Device 3 appears: a new file whose header declares it.
        r.record(&range(300.0, 3)).unwrap();
        r.flush().unwrap();
        let mut files = vec![path.clone()];
        for n in 1..=3 {
            let p = PathBuf::from(format!("{}.{n}", path.display()));
            assert!(p.exists(), "{}", p.display());
            files.push(p);
        }
        assert!(
            !PathBuf::from(format!("{}.4", path.display())).exists(),
            "keep = 3"
        );
        for f in &files {
            let text = std::fs::read_to_string(f).unwrap();
            assert!(
                text.len() <= 4096 + 100,
                "{}: {} bytes",
                f.display(),
                text.len()
            );
            capture::read_str(&text, OnBadLine::Stop).unwrap();
        }
        let current =
            capture::read_str(&std::fs::read_to_string(&path).unwrap(), OnBadLine::Stop).unwrap();
        assert_eq!(current.header.devices.len(), 3);
        assert_eq!(current.records.len(), 1);
    }
}
