//! GeoCOM ASCII framing: CRC-16/ARC, request encoding, reply parsing with header and field
//! checks, and a line framer that survives garbage.

/// The start of every reply.
pub const REPLY_PREFIX: &[u8] = b"%R1P";
/// Longer lines are garbage (the longest reply used here is ~120 characters).
pub const MAX_LINE_BYTES: usize = 1024;

const fn crc_table() -> [u16; 256] {
    let mut t = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u16;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { (c >> 1) ^ 0xA001 } else { c >> 1 };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
}
static CRC_TABLE: [u16; 256] = crc_table();

/// CRC-16/ARC (poly 0x8005 reflected, init 0, no final xor).
pub fn crc16_arc(data: &[u8]) -> u16 {
    data.iter().fold(0u16, |crc, &b| {
        (crc >> 8) ^ CRC_TABLE[usize::from((crc ^ u16::from(b)) & 0xFF)]
    })
}

/// `%R1Q,<rpc>,<trid>[,<crc>]:<params>\r\n`.
pub fn encode_request(rpc: u16, trid: u16, params: &str, crc: bool) -> Vec<u8> {
    let line = if crc {
        let c = crc16_arc(format!("%R1Q,{rpc},{trid}:{params}").as_bytes());
        format!("%R1Q,{rpc},{trid},{c}:{params}\r\n")
    } else {
        format!("%R1Q,{rpc},{trid}:{params}\r\n")
    };
    line.into_bytes()
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ReplyError {
    #[error("not a reply (no %R1P)")]
    NotAReply,
    #[error("non-printable byte in reply")]
    BadCharacter,
    #[error("malformed header")]
    Header,
    #[error("bad header field `{0}`")]
    HeaderField(&'static str),
    #[error("CRC mismatch: sent {sent}, computed {computed}")]
    Crc { sent: u16, computed: u16 },
    #[error("reply without the CRC field")]
    MissingCrc,
    #[error("reply without a return code")]
    MissingReturnCode,
    #[error("unterminated string")]
    Unterminated,
    #[error("expected {expected} values, got {got}")]
    FieldCount { expected: usize, got: usize },
    #[error("value {index} `{text}` is not a {kind}")]
    Value {
        index: usize,
        text: String,
        kind: &'static str,
    },
    #[error("line longer than {MAX_LINE_BYTES} bytes")]
    TooLong,
}

/// One decoded reply. `values` are the parameters after the RPC's return code.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub com_rc: u32,
    pub trid: u16,
    pub crc: Option<u16>,
    pub rc: u32,
    pub values: Vec<String>,
}

impl Reply {
    pub fn expect_values(&self, n: usize) -> Result<(), ReplyError> {
        if self.values.len() == n {
            Ok(())
        } else {
            Err(ReplyError::FieldCount {
                expected: n,
                got: self.values.len(),
            })
        }
    }

    fn value(&self, index: usize) -> Result<&str, ReplyError> {
        self.values
            .get(index)
            .map(String::as_str)
            .ok_or(ReplyError::FieldCount {
                expected: index + 1,
                got: self.values.len(),
            })
    }

    /// A finite floating-point value.
    pub fn f64_at(&self, index: usize) -> Result<f64, ReplyError> {
        let text = self.value(index)?;
        match text.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(ReplyError::Value {
                index,
                text: text.chars().take(32).collect(),
                kind: "finite number",
            }),
        }
    }

    /// A double-quoted string (`\"` inside unescaped).
    pub fn string_at(&self, index: usize) -> Result<String, ReplyError> {
        let text = self.value(index)?;
        match text.strip_prefix('"').and_then(|t| t.strip_suffix('"')) {
            Some(inner) => Ok(inner.replace("\\\"", "\"")),
            None => Err(ReplyError::Value {
                index,
                text: text.chars().take(32).collect(),
                kind: "quoted string",
            }),
        }
    }

    pub fn i64_at(&self, index: usize) -> Result<i64, ReplyError> {
        let text = self.value(index)?;
        text.parse::<i64>().map_err(|_| ReplyError::Value {
            index,
            text: text.chars().take(32).collect(),
            kind: "integer",
        })
    }
}

/// A reply and the number of garbage bytes found before it on its line.
#[derive(Debug, Clone, PartialEq)]
pub struct ParsedLine {
    pub reply: Reply,
    pub garbage_prefix: usize,
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Splits at commas outside double-quoted strings (GeoCOM strings escape `"` with `\`).
fn split_params(s: &str) -> Result<Vec<String>, ReplyError> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut in_str = false;
    let mut escaped = false;
    for c in s.chars() {
        if in_str {
            cur.push(c);
            if escaped {
                escaped = false;
            } else if c == '\\' {
                escaped = true;
            } else if c == '"' {
                in_str = false;
            }
        } else if c == ',' {
            out.push(std::mem::take(&mut cur));
        } else {
            if c == '"' {
                in_str = true;
            }
            cur.push(c);
        }
    }
    if in_str {
        return Err(ReplyError::Unterminated);
    }
    out.push(cur);
    Ok(out)
}

/// Parses one line (terminator removed). Bytes before `%R1P` are reported as garbage;
/// with `require_crc` a reply without the CRC field is rejected; a present CRC is always checked.
pub fn parse_line(line: &[u8], require_crc: bool) -> Result<ParsedLine, ReplyError> {
    if line.len() > MAX_LINE_BYTES {
        return Err(ReplyError::TooLong);
    }
    let start = find(line, REPLY_PREFIX).ok_or(ReplyError::NotAReply)?;
    let mut body = line.get(start..).ok_or(ReplyError::NotAReply)?;
    while let [rest @ .., b'\r' | b'\n'] = body {
        body = rest;
    }
    if body.iter().any(|&b| !(0x20..=0x7E).contains(&b)) {
        return Err(ReplyError::BadCharacter);
    }
    let text = std::str::from_utf8(body).map_err(|_| ReplyError::BadCharacter)?;
    let (header, params) = text.split_once(':').ok_or(ReplyError::Header)?;
    let fields: Vec<&str> = header.split(',').collect();
    let (com, trid, crc) = match fields.as_slice() {
        ["%R1P", com, trid] => (*com, *trid, None),
        ["%R1P", com, trid, crc] => (*com, *trid, Some(*crc)),
        _ => return Err(ReplyError::Header),
    };
    let com_rc: u32 = com.parse().map_err(|_| ReplyError::HeaderField("RC_COM"))?;
    let trid: u16 = trid.parse().map_err(|_| ReplyError::HeaderField("TrId"))?;
    let crc = match crc {
        Some(c) => {
            let sent: u16 = c.parse().map_err(|_| ReplyError::HeaderField("CRC"))?;
            let unsigned = format!("%R1P,{com},{}:{params}", fields.get(2).copied().unwrap_or(""));
            let computed = crc16_arc(unsigned.as_bytes());
            if sent != computed {
                return Err(ReplyError::Crc { sent, computed });
            }
            Some(sent)
        }
        None if require_crc => return Err(ReplyError::MissingCrc),
        None => None,
    };
    let mut values = split_params(params)?;
    let rc = if values.len() == 1 && values.first().is_some_and(String::is_empty) {
        if com_rc == 0 {
            return Err(ReplyError::MissingReturnCode);
        }
        values.clear();
        com_rc
    } else {
        let first = values.remove(0);
        first.parse::<u32>().map_err(|_| ReplyError::Value {
            index: 0,
            text: first.chars().take(32).collect(),
            kind: "return code",
        })?
    };
    Ok(ParsedLine {
        reply: Reply {
            com_rc,
            trid,
            crc,
            rc,
            values,
        },
        garbage_prefix: start,
    })
}

/// The transaction id of a reply-like line that failed to parse (CRC mismatch, missing
/// fields), if its header still shows one: tells "my reply, corrupt" from garbage.
pub fn peek_trid(line: &[u8]) -> Option<u16> {
    let start = find(line, REPLY_PREFIX)?;
    let rest = line.get(start..)?;
    let header_end = rest.iter().position(|&b| b == b':')?;
    let header = std::str::from_utf8(rest.get(..header_end)?).ok()?;
    header.split(',').nth(2)?.parse().ok()
}

/// What the line framer hands out.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LineEvent {
    /// A line without its terminator (CR LF, or LF alone).
    Line(Vec<u8>),
    /// A run of bytes longer than [`MAX_LINE_BYTES`] without a terminator was dropped.
    Overflow(usize),
}

/// Splits a byte stream into lines; bounded memory whatever arrives.
#[derive(Debug, Default)]
pub struct LineFramer {
    buf: Vec<u8>,
    /// Inside an over-long run: bytes are dropped up to the next terminator.
    dropping: bool,
}

impl LineFramer {
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    pub fn clear(&mut self) {
        self.buf.clear();
        self.dropping = false;
    }

    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    pub fn next_event(&mut self) -> Option<LineEvent> {
        loop {
            match self.buf.iter().position(|&b| b == b'\n') {
                Some(i) if self.dropping => {
                    self.buf.drain(..=i);
                    self.dropping = false;
                }
                Some(i) => {
                    let mut line: Vec<u8> = self.buf.drain(..=i).collect();
                    line.pop();
                    if line.last() == Some(&b'\r') {
                        line.pop();
                    }
                    return Some(if line.len() > MAX_LINE_BYTES {
                        LineEvent::Overflow(line.len())
                    } else {
                        LineEvent::Line(line)
                    });
                }
                None if self.dropping => {
                    self.buf.clear();
                    return None;
                }
                None if self.buf.len() > MAX_LINE_BYTES => {
                    let n = self.buf.len();
                    self.buf.clear();
                    self.dropping = true;
                    return Some(LineEvent::Overflow(n));
                }
                None => return None,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_matches_known_values() {
        // CRC-16/ARC check value.
        assert_eq!(crc16_arc(b"123456789"), 0xBB3D);
        // A reply verified against an instrument by GeoComPy's documentation.
        assert_eq!(crc16_arc(b"%R1P,0,11:0"), 22896);
        let p = parse_line(b"%R1P,0,11,22896:0", true).unwrap();
        assert_eq!((p.reply.trid, p.reply.rc, p.reply.crc), (11, 0, Some(22896)));
    }

    #[test]
    fn requests() {
        assert_eq!(encode_request(2167, 7, "0,1", false), b"%R1Q,2167,7:0,1\r\n");
        let r = String::from_utf8(encode_request(0, 11, "", true)).unwrap();
        let c = crc16_arc(b"%R1Q,0,11:");
        assert_eq!(r, format!("%R1Q,0,11,{c}:\r\n"));
    }

    #[test]
    fn replies_and_their_errors() {
        let p = parse_line(b"%R1P,0,3:1285,0.5,1.2,\"a,b\"", false).unwrap();
        assert_eq!(p.reply.rc, 1285);
        assert_eq!(p.reply.values, vec!["0.5", "1.2", "\"a,b\""]);
        assert_eq!(p.reply.f64_at(1), Ok(1.2));
        assert!(p.reply.expect_values(2).is_err());
        assert!(p.reply.f64_at(2).is_err());
        assert!(p.reply.f64_at(9).is_err());
        let g = parse_line(b"x\x01y%R1P,0,4:0", false).unwrap();
        assert_eq!(g.garbage_prefix, 3);
        assert_eq!(parse_line(b"%R1P,0,4:0", true), Err(ReplyError::MissingCrc));
        assert!(matches!(
            parse_line(b"%R1P,0,11,22897:0", true),
            Err(ReplyError::Crc { .. })
        ));
        assert_eq!(parse_line(b"hello", false), Err(ReplyError::NotAReply));
        assert_eq!(parse_line(b"%R1P,0", false), Err(ReplyError::Header));
        assert_eq!(
            parse_line(b"%R1P,0,70000:0", false),
            Err(ReplyError::HeaderField("TrId"))
        );
        assert_eq!(
            parse_line(b"%R1P,0,1:", false),
            Err(ReplyError::MissingReturnCode)
        );
        assert_eq!(parse_line(b"%R1P,3080,1:", false).unwrap().reply.rc, 3080);
        assert_eq!(
            parse_line(b"%R1P,0,1:0,\"ab", false),
            Err(ReplyError::Unterminated)
        );
        assert!(parse_line(b"%R1P,0,1:x", false).is_err());
        assert!(
            parse_line(b"%R1P,0,1:0,inf", false)
                .unwrap()
                .reply
                .f64_at(0)
                .is_err()
        );
    }

    #[test]
    fn framer_lines_and_overflow() {
        let mut f = LineFramer::default();
        f.push(b"%R1P,0,1:0\r\nab");
        assert_eq!(f.next_event(), Some(LineEvent::Line(b"%R1P,0,1:0".to_vec())));
        assert_eq!(f.next_event(), None);
        f.push(b"c\n");
        assert_eq!(f.next_event(), Some(LineEvent::Line(b"abc".to_vec())));
        f.push(&vec![b'x'; MAX_LINE_BYTES + 10]);
        assert!(matches!(f.next_event(), Some(LineEvent::Overflow(_))));
        f.push(&vec![b'x'; MAX_LINE_BYTES + 10]);
        assert_eq!(f.next_event(), None);
        f.push(b"yy\n%R1P,0,2:0\n");
        assert_eq!(f.next_event(), Some(LineEvent::Line(b"%R1P,0,2:0".to_vec())));
    }
}
