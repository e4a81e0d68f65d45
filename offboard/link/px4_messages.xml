<?xml version="1.0"?>
<!-- PX4 messages pymavlink 2.4.50 has in no dialect (MAVLink's development.xml / common.xml of 2024-26,
     field order and types as there: they fix each message's CRC extra). offboard.link.dialect adds them
     to pymavlink's development dialect. -->
<mavlink>
  <version>3</version>
  <dialect>0</dialect>
  <messages>
    <message id="8" name="LINK_NODE_STATUS">
      <description>Status generated in each node in the communication chain and injected into MAVLink stream.</description>
      <field type="uint64_t" name="timestamp" units="ms">Timestamp (time since system boot).</field>
      <field type="uint8_t" name="tx_buf" units="%">Remaining free transmit buffer space</field>
      <field type="uint8_t" name="rx_buf" units="%">Remaining free receive buffer space</field>
      <field type="uint32_t" name="tx_rate" units="bytes/s">Transmit rate</field>
      <field type="uint32_t" name="rx_rate" units="bytes/s">Receive rate</field>
      <field type="uint16_t" name="rx_parse_err" units="bytes">Number of bytes that could not be parsed correctly.</field>
      <field type="uint16_t" name="tx_overflows" units="bytes">Transmit buffer overflows.</field>
      <field type="uint16_t" name="rx_overflows" units="bytes">Receive buffer overflows.</field>
      <field type="uint32_t" name="messages_sent">Messages sent</field>
      <field type="uint32_t" name="messages_received">Messages received (estimated from counting seq)</field>
      <field type="uint32_t" name="messages_lost">Messages lost (estimated from counting seq)</field>
    </message>
    <message id="380" name="TIME_ESTIMATE_TO_TARGET">
      <description>Time/duration estimates for various events and actions given the current vehicle state and position.</description>
      <field type="int32_t" name="safe_return" units="s">Estimated time to complete the vehicle's configured "safe return" action from its current position, or -1 if no estimate is available.</field>
      <field type="int32_t" name="land" units="s">Estimated time for vehicle to complete the LAND action from its current position, or -1.</field>
      <field type="int32_t" name="mission_next_item" units="s">Estimated time for reaching/completing the currently active mission item, or -1.</field>
      <field type="int32_t" name="mission_end" units="s">Estimated time for completing the current mission, or -1.</field>
      <field type="int32_t" name="commanded_action" units="s">Estimated time for completing the current commanded action, or -1.</field>
    </message>
    <message id="395" name="COMPONENT_INFORMATION">
      <description>Component information message (deprecated for COMPONENT_METADATA, still sent).</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="uint32_t" name="general_metadata_file_crc">CRC32 of the general metadata file.</field>
      <field type="char[100]" name="general_metadata_uri">MAVLink FTP URI for the general metadata file (COMP_METADATA_TYPE_GENERAL).</field>
      <field type="uint32_t" name="peripherals_metadata_file_crc">CRC32 of peripherals metadata file.</field>
      <field type="char[100]" name="peripherals_metadata_uri">(Optional) MAVLink FTP URI for the peripherals metadata file.</field>
    </message>
    <message id="397" name="COMPONENT_METADATA">
      <description>Where the component's general metadata file is (MAVLink FTP URI).</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="uint32_t" name="file_crc">CRC32 of the general metadata file.</field>
      <field type="char[100]" name="uri">MAVLink FTP URI for the general metadata file (COMP_METADATA_TYPE_GENERAL).</field>
    </message>
    <message id="410" name="EVENT">
      <description>Event message (the events protocol): id and arguments, text from the component's event metadata.</description>
      <field type="uint8_t" name="destination_component">Component ID</field>
      <field type="uint8_t" name="destination_system">System ID</field>
      <field type="uint32_t" name="id">Event ID (as defined in the component metadata)</field>
      <field type="uint32_t" name="event_time_boot_ms" units="ms">Timestamp (time since system boot when the event happened).</field>
      <field type="uint16_t" name="sequence">Sequence number.</field>
      <field type="uint8_t" name="log_levels">Log levels: 4 bits MSB: internal, 4 bits LSB: external.</field>
      <field type="uint8_t[40]" name="arguments">Arguments (depend on event ID).</field>
    </message>
    <message id="411" name="CURRENT_EVENT_SEQUENCE">
      <description>Regular broadcast for the current latest event sequence number for a component.</description>
      <field type="uint16_t" name="sequence">Sequence number.</field>
      <field type="uint8_t" name="flags">Flag bitset (MAV_EVENT_CURRENT_SEQUENCE_FLAGS).</field>
    </message>
    <message id="412" name="REQUEST_EVENT">
      <description>Request one or more events to be (re-)sent.</description>
      <field type="uint8_t" name="target_system">System ID</field>
      <field type="uint8_t" name="target_component">Component ID</field>
      <field type="uint16_t" name="first_sequence">First sequence number of the requested event.</field>
      <field type="uint16_t" name="last_sequence">Last sequence number of the requested event.</field>
    </message>
    <message id="413" name="RESPONSE_EVENT_ERROR">
      <description>Response to a REQUEST_EVENT in case of an error.</description>
      <field type="uint8_t" name="target_system">System ID</field>
      <field type="uint8_t" name="target_component">Component ID</field>
      <field type="uint16_t" name="sequence">Sequence number.</field>
      <field type="uint16_t" name="sequence_oldest_available">Oldest Sequence number that is still available after the sequence set in REQUEST_EVENT.</field>
      <field type="uint8_t" name="reason">Error reason (MAV_EVENT_ERROR_REASON).</field>
    </message>
  </messages>
</mavlink>
