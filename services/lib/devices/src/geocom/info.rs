//! The instrument's identification: CSV_GetInstrumentName, CSV_GetInstrumentNo and
//! CSV_GetSWVersion through the [`Client`], each reply's field count checked.

use super::client::{CallError, Client};
use super::frame::{Reply, ReplyError};
use super::rpc;
use std::time::Duration;

/// Name, serial number and firmware of an instrument.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InstrumentInfo {
    pub name: String,
    pub serial_number: i64,
    /// Release, version, subversion.
    pub firmware: (i64, i64, i64),
}

impl std::fmt::Display for InstrumentInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (r, v, s) = self.firmware;
        write!(
            f,
            "{}, serial {}, firmware {r}.{v}.{s}",
            self.name, self.serial_number
        )
    }
}

#[derive(Debug, thiserror::Error)]
pub enum InfoError {
    #[error("RPC {rpc}: {source}")]
    Call {
        rpc: u16,
        #[source]
        source: CallError,
    },
    #[error("RPC {rpc} answered return code {rc}")]
    ReturnCode { rpc: u16, rc: u32 },
    #[error("RPC {rpc}: {source}")]
    Reply {
        rpc: u16,
        #[source]
        source: ReplyError,
    },
}

fn call(client: &mut Client, rpc: u16, fields: usize, timeout: Duration) -> Result<Reply, InfoError> {
    let reply = client
        .call_with_timeout(rpc, "", timeout)
        .map_err(|source| InfoError::Call { rpc, source })?
        .reply;
    if reply.rc != 0 {
        return Err(InfoError::ReturnCode { rpc, rc: reply.rc });
    }
    reply
        .expect_values(fields)
        .map_err(|source| InfoError::Reply { rpc, source })?;
    Ok(reply)
}

/// Asks the instrument who it is (three calls, each within `timeout`; the first failure ends it).
pub fn instrument_info(client: &mut Client, timeout: Duration) -> Result<InstrumentInfo, InfoError> {
    let reply = |rpc, source| InfoError::Reply { rpc, source };
    let r = call(client, rpc::CSV_GET_INSTRUMENT_NAME, 1, timeout)?;
    let name = r
        .string_at(0)
        .map_err(|e| reply(rpc::CSV_GET_INSTRUMENT_NAME, e))?;
    let r = call(client, rpc::CSV_GET_INSTRUMENT_NO, 1, timeout)?;
    let serial_number = r.i64_at(0).map_err(|e| reply(rpc::CSV_GET_INSTRUMENT_NO, e))?;
    let r = call(client, rpc::CSV_GET_SW_VERSION, 3, timeout)?;
    let v = |i| r.i64_at(i).map_err(|e| reply(rpc::CSV_GET_SW_VERSION, e));
    let firmware = (v(0)?, v(1)?, v(2)?);
    Ok(InstrumentInfo {
        name,
        serial_number,
        firmware,
    })
}
