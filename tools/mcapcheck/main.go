// mcapcheck reads an MCAP file with the official Go library (github.com/foxglove/mcap/go/mcap)
// and prints a JSON report: per channel its topic, schema name and encodings, the message
// count (counted while reading, and from the summary statistics), the first and last log
// time, and, for JSON-encoded channels with a JSON Schema, whether every message decodes
// as a JSON object carrying the schema's required top-level fields with the declared
// top-level types (and counts the messages whose {"sec","nsec"} "timestamp" field differs
// from their log time). It is uwbloc's independent check of its own MCAP writer (issue 2 §7):
// nothing here shares code with the Python writer or reader.
//
// Usage: mcapcheck [-dump] FILE.mcap
//
//	-dump  also print every message (file order, read through the index) as
//	       {"topic","log_time","publish_time","sequence","data"} in "messages".
//
// Exit status: 0 when the file reads and every check passes, 1 when a check fails
// (the report says which), 2 when the file cannot be read at all.
package main

import (
	"bytes"
	"encoding/json"
	"errors"
	"flag"
	"fmt"
	"io"
	"math"
	"os"
	"sort"

	"github.com/foxglove/mcap/go/mcap"
)

type channelReport struct {
	ID              uint16   `json:"id"`
	Topic           string   `json:"topic"`
	SchemaName      string   `json:"schema_name"`
	SchemaEncoding  string   `json:"schema_encoding"`
	MessageEncoding string   `json:"message_encoding"`
	Required        []string `json:"required"`
	Count           uint64   `json:"count"`
	StatsCount      uint64   `json:"stats_count"`
	LinearCount     uint64   `json:"linear_count"`
	FirstLogTime    *uint64  `json:"first_log_time"`
	LastLogTime     *uint64  `json:"last_log_time"`
	LogTimeOrdered  bool     `json:"log_time_ordered"`
	SequenceOK      bool     `json:"sequence_ok"`
	Decoded         uint64   `json:"decoded"`
	TimestampField  uint64   `json:"timestamp_field"`
	TimestampDiffer uint64   `json:"timestamp_differs"`
	Invalid         uint64   `json:"invalid"`
	Errors          []string `json:"errors"`

	props     map[string]interface{}
	lastTime  uint64
	lastSeq   int64
	checkJSON bool
}

type message struct {
	Topic       string          `json:"topic"`
	LogTime     uint64          `json:"log_time"`
	PublishTime uint64          `json:"publish_time"`
	Sequence    uint32          `json:"sequence"`
	Data        json.RawMessage `json:"data"`
}

type report struct {
	File       string                       `json:"file"`
	Library    string                       `json:"library"`
	Profile    string                       `json:"profile"`
	Statistics map[string]uint64            `json:"statistics"`
	Metadata   map[string]map[string]string `json:"metadata"`
	Channels   []*channelReport             `json:"channels"`
	Errors     []string                     `json:"errors"`
	OK         bool                         `json:"ok"`
	Messages   []message                    `json:"messages,omitempty"`
}

const maxErrors = 10

func (c *channelReport) fail(format string, args ...interface{}) {
	c.Invalid++
	if len(c.Errors) < maxErrors {
		c.Errors = append(c.Errors, fmt.Sprintf(format, args...))
	}
}

// typeOK reports whether a decoded JSON value matches a JSON Schema "type" (string or list).
func typeOK(v interface{}, t interface{}) bool {
	switch tt := t.(type) {
	case string:
		switch tt {
		case "null":
			return v == nil
		case "boolean":
			_, ok := v.(bool)
			return ok
		case "string":
			_, ok := v.(string)
			return ok
		case "number":
			_, ok := v.(json.Number)
			return ok
		case "integer":
			n, ok := v.(json.Number)
			if !ok {
				return false
			}
			f, err := n.Float64()
			return err == nil && f == math.Trunc(f)
		case "array":
			_, ok := v.([]interface{})
			return ok
		case "object":
			_, ok := v.(map[string]interface{})
			return ok
		}
		return true // unknown type keyword: do not judge
	case []interface{}:
		for _, x := range tt {
			if typeOK(v, x) {
				return true
			}
		}
		return false
	}
	return true // no "type": anything goes
}

func (c *channelReport) check(seq int, logTime uint64, data []byte) {
	dec := json.NewDecoder(bytes.NewReader(data))
	dec.UseNumber()
	var v interface{}
	if err := dec.Decode(&v); err != nil {
		c.fail("message %d: not JSON: %v", seq, err)
		return
	}
	if dec.More() {
		c.fail("message %d: trailing data after the JSON value", seq)
		return
	}
	obj, ok := v.(map[string]interface{})
	if !ok {
		c.fail("message %d: not a JSON object", seq)
		return
	}
	for _, k := range c.Required {
		if _, ok := obj[k]; !ok {
			c.fail("message %d: required field %q missing", seq, k)
			return
		}
	}
	// a Foxglove-style {"sec","nsec"} timestamp field should be the message's log time
	if ts, ok := obj["timestamp"].(map[string]interface{}); ok {
		sec, ok1 := ts["sec"].(json.Number)
		nsec, ok2 := ts["nsec"].(json.Number)
		if ok1 && ok2 {
			c.TimestampField++
			si, e1 := sec.Int64()
			ni, e2 := nsec.Int64()
			if e1 != nil || e2 != nil || si < 0 || ni < 0 || ni > 999999999 || uint64(si)*1000000000+uint64(ni) != logTime {
				c.TimestampDiffer++
			}
		}
	}
	for k, val := range obj {
		p, ok := c.props[k].(map[string]interface{})
		if !ok {
			continue
		}
		if t, ok := p["type"]; ok && !typeOK(val, t) {
			c.fail("message %d: field %q: %v is not of type %v", seq, k, val, t)
			return
		}
	}
	c.Decoded++
}

func run(path string, dump bool) (*report, int) {
	rep := &report{File: path, Statistics: map[string]uint64{}, Metadata: map[string]map[string]string{},
		Channels: []*channelReport{}, Errors: []string{}}
	f, err := os.Open(path)
	if err != nil {
		rep.Errors = append(rep.Errors, err.Error())
		return rep, 2
	}
	defer f.Close()
	reader, err := mcap.NewReader(f)
	if err != nil {
		rep.Errors = append(rep.Errors, "open: "+err.Error())
		return rep, 2
	}
	info, err := reader.Info()
	if err != nil {
		rep.Errors = append(rep.Errors, "summary: "+err.Error())
		return rep, 2
	}
	if info.Header != nil {
		rep.Library, rep.Profile = info.Header.Library, info.Header.Profile
	}
	chans := map[uint16]*channelReport{}
	ids := make([]int, 0, len(info.Channels))
	for id := range info.Channels {
		ids = append(ids, int(id))
	}
	sort.Ints(ids)
	for _, i := range ids {
		ch := info.Channels[uint16(i)]
		cr := &channelReport{ID: ch.ID, Topic: ch.Topic, MessageEncoding: ch.MessageEncoding, Required: []string{},
			Errors: []string{}, LogTimeOrdered: true, SequenceOK: true, lastSeq: -1}
		if s, ok := info.Schemas[ch.SchemaID]; ok && s != nil {
			cr.SchemaName, cr.SchemaEncoding = s.Name, s.Encoding
			if s.Encoding == "jsonschema" {
				var js map[string]interface{}
				if err := json.Unmarshal(s.Data, &js); err != nil {
					cr.fail("schema %q is not valid JSON: %v", s.Name, err)
				} else {
					if req, ok := js["required"].([]interface{}); ok {
						for _, r := range req {
							if rs, ok := r.(string); ok {
								cr.Required = append(cr.Required, rs)
							}
						}
					}
					cr.props, _ = js["properties"].(map[string]interface{})
				}
			}
		}
		cr.checkJSON = ch.MessageEncoding == "json"
		if info.Statistics != nil {
			cr.StatsCount = info.Statistics.ChannelMessageCounts[ch.ID]
		}
		chans[ch.ID] = cr
		rep.Channels = append(rep.Channels, cr)
	}
	if st := info.Statistics; st != nil {
		rep.Statistics["message_count"] = st.MessageCount
		rep.Statistics["channel_count"] = uint64(st.ChannelCount)
		rep.Statistics["schema_count"] = uint64(st.SchemaCount)
		rep.Statistics["chunk_count"] = uint64(st.ChunkCount)
		rep.Statistics["metadata_count"] = uint64(st.MetadataCount)
		rep.Statistics["message_start_time"] = st.MessageStartTime
		rep.Statistics["message_end_time"] = st.MessageEndTime
	} else {
		rep.Errors = append(rep.Errors, "no statistics record in the summary")
	}
	if len(info.ChunkIndexes) == 0 && info.Statistics != nil && info.Statistics.MessageCount > 0 {
		rep.Errors = append(rep.Errors, "no chunk index in the summary")
	}
	for _, mi := range info.MetadataIndexes {
		md, err := reader.GetMetadata(mi.Offset)
		if err != nil {
			rep.Errors = append(rep.Errors, "metadata: "+err.Error())
			continue
		}
		rep.Metadata[md.Name] = md.Metadata
	}

	// 1. read through the index, in file order: counts, times, content
	it, err := reader.Messages(mcap.UsingIndex(true), mcap.InOrder(mcap.FileOrder))
	if err != nil {
		rep.Errors = append(rep.Errors, "indexed read: "+err.Error())
		return rep, 2
	}
	var total uint64
	msg := &mcap.Message{}
	for {
		_, ch, m, err := it.NextInto(msg)
		if errors.Is(err, io.EOF) {
			break
		}
		if err != nil {
			rep.Errors = append(rep.Errors, "indexed read: "+err.Error())
			return rep, 2
		}
		total++
		cr, ok := chans[ch.ID]
		if !ok {
			rep.Errors = append(rep.Errors, fmt.Sprintf("message on channel %d missing from the summary", ch.ID))
			continue
		}
		if cr.FirstLogTime == nil || m.LogTime < *cr.FirstLogTime {
			t := m.LogTime
			cr.FirstLogTime = &t
		}
		if cr.LastLogTime == nil || m.LogTime > *cr.LastLogTime {
			t := m.LogTime
			cr.LastLogTime = &t
		}
		if cr.Count > 0 && m.LogTime < cr.lastTime {
			cr.LogTimeOrdered = false
		}
		// a channel's sequence numbers count up by one from its first message's (0 or 1:
		// writers differ; the Foxglove SDK's numbers from 1)
		if cr.Count == 0 && m.Sequence > 1 || cr.Count > 0 && int64(m.Sequence) != cr.lastSeq+1 {
			cr.SequenceOK = false
		}
		cr.lastSeq = int64(m.Sequence)
		cr.lastTime = m.LogTime
		cr.Count++
		if cr.checkJSON {
			cr.check(int(cr.Count-1), m.LogTime, m.Data)
		}
		if dump {
			d := make([]byte, len(m.Data))
			copy(d, m.Data)
			if !json.Valid(d) {
				d, _ = json.Marshal(string(d))
			}
			rep.Messages = append(rep.Messages, message{ch.Topic, m.LogTime, m.PublishTime, m.Sequence, d})
		}
	}

	// 2. read again linearly without the index: the two paths must agree
	if _, err := f.Seek(0, io.SeekStart); err != nil {
		rep.Errors = append(rep.Errors, "seek: "+err.Error())
		return rep, 2
	}
	lin, err := mcap.NewReader(f)
	if err == nil {
		var it2 mcap.MessageIterator
		it2, err = lin.Messages(mcap.UsingIndex(false))
		for err == nil {
			var ch *mcap.Channel
			_, ch, _, err = it2.NextInto(msg)
			if err == nil {
				if cr, ok := chans[ch.ID]; ok {
					cr.LinearCount++
				}
			}
		}
		if !errors.Is(err, io.EOF) {
			rep.Errors = append(rep.Errors, "linear read: "+err.Error())
		}
	} else {
		rep.Errors = append(rep.Errors, "linear read: "+err.Error())
	}

	if info.Statistics != nil && total != info.Statistics.MessageCount {
		rep.Errors = append(rep.Errors, fmt.Sprintf("read %d messages, statistics say %d", total, info.Statistics.MessageCount))
	}
	for _, cr := range rep.Channels {
		if cr.Count != cr.StatsCount || cr.Count != cr.LinearCount {
			rep.Errors = append(rep.Errors, fmt.Sprintf("%s: %d messages via the index, %d linearly, %d in statistics",
				cr.Topic, cr.Count, cr.LinearCount, cr.StatsCount))
		}
		if cr.Invalid > 0 {
			rep.Errors = append(rep.Errors, fmt.Sprintf("%s: %d invalid messages", cr.Topic, cr.Invalid))
		}
		if cr.checkJSON && cr.SchemaEncoding != "jsonschema" {
			rep.Errors = append(rep.Errors, fmt.Sprintf("%s: JSON channel without a jsonschema schema", cr.Topic))
		}
	}
	rep.OK = len(rep.Errors) == 0
	if !rep.OK {
		return rep, 1
	}
	return rep, 0
}

func main() {
	dump := flag.Bool("dump", false, "also print every message")
	flag.Usage = func() {
		fmt.Fprintln(os.Stderr, "usage: mcapcheck [-dump] FILE.mcap")
		flag.PrintDefaults()
	}
	flag.Parse()
	if flag.NArg() != 1 {
		flag.Usage()
		os.Exit(2)
	}
	rep, code := run(flag.Arg(0), *dump)
	enc := json.NewEncoder(os.Stdout)
	enc.SetIndent("", " ")
	if err := enc.Encode(rep); err != nil {
		fmt.Fprintln(os.Stderr, err)
		os.Exit(2)
	}
	os.Exit(code)
}
