//! The files a logger writes in commits: every checkpoint leaves a finished file on disk
//! (for an MCAP: the chunk plus DataEnd, Footer and magic), and a file left unfinished by a
//! kill during the one write is repaired before the next logger starts its segment.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::Path;
use std::rc::Rc;

use finstack_data::recording::is_finished_mcap_file;

/// A file written in commits. Bytes written to it are kept in memory; [`CommitFile::commit`]
/// puts them on disk in one positioned write at the end of what was committed before,
/// followed by `tail`, bytes that make the file complete as it stands (for an MCAP: DataEnd,
/// Footer, magic) and that the next commit overwrites. After a failed commit the file is cut
/// back to its last commit (plus the tail), and every later write is discarded.
pub struct CommitFile {
    file: File,
    committed: u64,
    pending: Vec<u8>,
    tail: Vec<u8>,
    scratch: Vec<u8>,
    failed: Option<String>,
    closed: bool,
}

impl CommitFile {
    /// Creates (truncates) `path`; `tail` is appended at every commit.
    pub fn create(path: &Path, tail: Vec<u8>) -> io::Result<Self> {
        let file = File::options().read(true).write(true).create(true).truncate(true).open(path)?;
        Ok(Self { file, committed: 0, pending: Vec::new(), tail, scratch: Vec::new(), failed: None, closed: false })
    }

    /// Bytes committed plus pending: the offset of the next byte written.
    pub fn position(&self) -> u64 {
        self.committed + self.pending.len() as u64
    }

    /// The first error, if a commit failed.
    pub fn failed(&self) -> Option<&str> {
        self.failed.as_deref()
    }

    /// Puts the pending bytes and the tail on disk (one `pwrite`).
    pub fn commit(&mut self) -> io::Result<()> {
        self.commit_with_tail(true)
    }

    /// The last commit: the pending bytes without a tail (the writer wrote its own end);
    /// later writes are discarded.
    pub fn commit_final(&mut self) -> io::Result<()> {
        let r = self.commit_with_tail(false);
        self.closed = true;
        r
    }

    fn commit_with_tail(&mut self, with_tail: bool) -> io::Result<()> {
        if let Some(e) = &self.failed {
            return Err(io::Error::other(e.clone()));
        }
        self.scratch.clear();
        self.scratch.extend_from_slice(&self.pending);
        if with_tail {
            self.scratch.extend_from_slice(&self.tail);
        }
        let result = self.file.write_all_at(&self.scratch, self.committed).and_then(|()| {
            let end = self.committed + self.scratch.len() as u64;
            // a final end shorter than the interim one it replaces: cut what is left of it
            if self.file.metadata()?.len() > end {
                self.file.set_len(end)?;
            }
            Ok(())
        });
        match result {
            Ok(()) => {
                self.committed += self.pending.len() as u64;
                self.pending.clear();
                Ok(())
            }
            Err(e) => {
                // Back to the last commit: cutting frees the blocks the failed write took, so
                // the previous tail fits again.
                let _ = self.file.set_len(self.committed);
                let _ = self.file.write_all_at(&self.tail, self.committed);
                self.pending = Vec::new();
                self.failed = Some(e.to_string());
                Err(e)
            }
        }
    }
}

impl Write for CommitFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if self.failed.is_none() && !self.closed {
            self.pending.extend_from_slice(buf);
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// A [`CommitFile`] shared between the MCAP writer (which owns its sink) and the recorder
/// (which commits it).
#[derive(Clone)]
pub struct SharedFile(pub Rc<RefCell<CommitFile>>);

impl Write for SharedFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.0.borrow_mut().write(buf)
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// Only reports the position (the MCAP writer is built with `disable_seeking`).
impl Seek for SharedFile {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        match pos {
            SeekFrom::Current(0) => Ok(self.0.borrow().position()),
            _ => Err(io::Error::new(io::ErrorKind::Unsupported, "the MCAP sink does not seek")),
        }
    }
}

/// The bytes that end an MCAP data section without a summary: DataEnd (no CRC), a Footer
/// whose summary offsets are 0, and the closing magic. Made by the mcap crate (an empty
/// file with no summary, minus its magic and header record).
pub fn mcap_end_without_summary() -> Vec<u8> {
    let mut w = mcap::WriteOptions::new()
        .use_chunks(false)
        .emit_summary_records(false)
        .emit_summary_offsets(false)
        .calculate_data_section_crc(false)
        .create(io::Cursor::new(Vec::new()))
        .expect("in-memory MCAP");
    w.finish().expect("in-memory MCAP");
    let bytes = w.into_inner().into_inner();
    // magic, then the header record: opcode (1 byte), length (u64 LE), body
    let m = mcap::MAGIC.len();
    let len = u64::from_le_bytes(bytes[m + 1..m + 9].try_into().expect("8 bytes"));
    bytes[m + 9 + len as usize..].to_vec()
}

/// Makes the MCAP file at `path` a finished file again when it is not (a logger killed in
/// the middle of a checkpoint's write, or an older logger's open chunk): the messages of
/// every complete chunk are re-written into a finished file that replaces it. Returns the
/// number of messages kept, or `None` when the file was already finished.
pub fn repair_segment(path: &Path) -> io::Result<Option<u64>> {
    // a finished file is told by its ends, without reading it (a long run's is GBs)
    if is_finished_mcap_file(path) {
        return Ok(None);
    }
    let bytes = std::fs::read(path)?;
    let tmp = path.with_extension("mcap.repair");
    let mut w = mcap::WriteOptions::new()
        .profile("")
        .library("finstack (repaired)")
        .create(io::BufWriter::new(File::create(&tmp)?))
        .map_err(io::Error::other)?;
    let mut channels: BTreeMap<u16, u16> = BTreeMap::new();
    let mut kept = 0u64;
    if let Ok(stream) = mcap::MessageStream::new(&bytes) {
        for msg in stream.map_while(Result::ok) {
            let id = match channels.get(&msg.channel.id) {
                Some(id) => *id,
                None => {
                    let schema_id = match &msg.channel.schema {
                        Some(s) => w.add_schema(&s.name, &s.encoding, &s.data).map_err(io::Error::other)?,
                        None => 0,
                    };
                    let id = w
                        .add_channel(
                            schema_id,
                            &msg.channel.topic,
                            &msg.channel.message_encoding,
                            &msg.channel.metadata,
                        )
                        .map_err(io::Error::other)?;
                    channels.insert(msg.channel.id, id);
                    id
                }
            };
            let header = mcap::records::MessageHeader {
                channel_id: id,
                sequence: msg.sequence,
                log_time: msg.log_time,
                publish_time: msg.publish_time,
            };
            w.write_to_known_channel(&header, &msg.data).map_err(io::Error::other)?;
            kept += 1;
        }
    }
    w.finish().map_err(io::Error::other)?;
    w.into_inner().flush()?;
    std::fs::rename(&tmp, path)?;
    Ok(Some(kept))
}
