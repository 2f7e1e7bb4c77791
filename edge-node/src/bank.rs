//! A filter bank: the CIR filters of one receiving device, one per transmitter, each created on
//! its channel's first CIR.

use std::collections::BTreeMap;

use cirrus_protocol::DeviceId;

use crate::cir_filter::{ChannelFilter, Cir, Outcome, Params, ParamsError, Radio, Stats};

/// The filters of one receiver, keyed by transmitter.
#[derive(Debug, Clone)]
pub struct FilterBank {
    params: Params,
    radio: Radio,
    channels: BTreeMap<DeviceId, ChannelFilter>,
}

impl FilterBank {
    /// An empty bank; `params` are checked now, so creating a channel later cannot fail.
    pub fn new(params: Params, radio: Radio) -> Result<Self, ParamsError> {
        // Building one filter validates the parameters and the radio together.
        ChannelFilter::new(params.clone(), radio)?;
        Ok(Self {
            params,
            radio,
            channels: BTreeMap::new(),
        })
    }

    /// Feed a CIR received from `tx`.
    pub fn update(&mut self, tx: DeviceId, cir: &Cir<'_>) -> Outcome {
        let filter = match self.channels.entry(tx) {
            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::btree_map::Entry::Vacant(e) => {
                // Validated in `new`, so this cannot fail.
                let f = ChannelFilter::new(self.params.clone(), self.radio).unwrap_or_else(|_| {
                    unreachable!("parameters were validated when the bank was built")
                });
                e.insert(f)
            }
        };
        filter.update(cir)
    }

    /// The filter of the channel from `tx`, if it has seen a CIR.
    pub fn channel(&self, tx: DeviceId) -> Option<&ChannelFilter> {
        self.channels.get(&tx)
    }

    /// Transmitters heard so far, ascending.
    pub fn transmitters(&self) -> impl Iterator<Item = DeviceId> + '_ {
        self.channels.keys().copied()
    }

    /// Counts over all channels.
    pub fn stats(&self) -> Stats {
        let mut total = Stats::default();
        for f in self.channels.values() {
            total.add(f.stats());
        }
        total
    }
}
