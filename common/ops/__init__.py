"""Operations: process groups, the Zenoh router, certificates, the impairment relay, netns labs, netcheck."""
