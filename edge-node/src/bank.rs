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

/// The filter banks of several receivers — a node speaking for a whole replayed network, the
/// `filter` command, an evaluator — each created on its receiver's first CIR.
#[derive(Debug, Clone)]
pub struct Receivers {
    params: Params,
    radio: Radio,
    banks: BTreeMap<DeviceId, FilterBank>,
}

impl Receivers {
    /// No receivers yet; `params` are checked now.
    pub fn new(params: Params, radio: Radio) -> Result<Self, ParamsError> {
        FilterBank::new(params.clone(), radio)?;
        Ok(Self {
            params,
            radio,
            banks: BTreeMap::new(),
        })
    }

    /// Feed a CIR received by `rx` from `tx`.
    pub fn update(&mut self, rx: DeviceId, tx: DeviceId, cir: &Cir<'_>) -> Outcome {
        let (params, radio) = (&self.params, self.radio);
        let bank = self.banks.entry(rx).or_insert_with(|| {
            // Validated in `new`, so this cannot fail.
            FilterBank::new(params.clone(), radio)
                .unwrap_or_else(|_| unreachable!("parameters were validated when built"))
        });
        bank.update(tx, cir)
    }

    /// The bank of receiver `rx`, once it has heard a CIR.
    pub fn bank(&self, rx: DeviceId) -> Option<&FilterBank> {
        self.banks.get(&rx)
    }

    /// Receivers heard so far, ascending.
    pub fn receivers(&self) -> impl Iterator<Item = DeviceId> + '_ {
        self.banks.keys().copied()
    }

    /// Channels (transmitter → receiver pairs) heard so far.
    pub fn channels(&self) -> usize {
        self.banks.values().map(|b| b.transmitters().count()).sum()
    }

    /// Counts of receiver `rx` (zero before its first CIR).
    pub fn stats(&self, rx: DeviceId) -> Stats {
        self.bank(rx).map(FilterBank::stats).unwrap_or_default()
    }

    /// Counts over every receiver.
    pub fn total(&self) -> Stats {
        let mut total = Stats::default();
        for b in self.banks.values() {
            total.add(&b.stats());
        }
        total
    }
}
